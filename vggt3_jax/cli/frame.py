"""`infer.py reconstruct` flags for the output's frame and cameras: --poses, --shared-camera,
--camera-model, --depth-size (the library side: Reconstruction.in_frame, with_shared_camera,
at_original_size, save(camera_model=, shared_camera=))."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from vggt3_jax.cli import console
from vggt3_jax.cli.common import UsageError


def add_args(p) -> None:
    p.add_argument("--poses", help="known camera poses for some or all views: a COLMAP model folder or images.txt, "
                                   "a nerfstudio transforms.json, or JSON {image name: 3×4/4×4 camera-from-world}; "
                                   "every output comes out in their frame and scale (a robust Sim(3) from the "
                                   "predicted cameras), the given views take them exactly, --ba holds them fixed")
    p.add_argument("--shared-camera", action="store_true",
                   help="one camera for all views (e.g. a video): fitted by --ba, else the predicted ones' median; "
                        "one camera in the COLMAP export")
    p.add_argument("--camera-model", choices=["PINHOLE", "SIMPLE_RADIAL", "OPENCV"], default="PINHOLE",
                   help="the COLMAP camera model --ba fits and the COLMAP export writes (zero distortion where "
                        "nothing estimated it; default PINHOLE)")
    p.add_argument("--depth-size", choices=["model", "original"], default="model",
                   help="depth, confidence and points at the model's input size (default) or each original "
                        "image's (crop/pad undone, removed regions invalid)")


def check(args) -> None:
    """Problems with these flags before any work (the poses file's content is read once the images are)."""
    from vggt3_jax.data.images import InputError

    if args.poses and not os.path.exists(args.poses):
        raise InputError(f"{args.poses}: no such file or folder; expected a COLMAP model, images.txt, "
                         "transforms.json or JSON of camera-from-world per image name")


def aligned(rec, args):
    """(rec in the frame of --poses, {view index: given pose}) or (rec, None) without --poses."""
    if not args.poses:
        return rec, None
    from vggt3_jax.reconstruction.poses import read_poses

    given, _ = read_poses(args.poses, rec.names)
    rec = rec.in_frame(args.poses)
    for line in rec.alignment.lines():
        console.say(line)
    return rec, given


def ba_options(args, given) -> dict:
    """refine()'s camera options from the flags (only those set, so a plain --ba asks for nothing new)."""
    out = {}
    if args.shared_camera:
        out["shared_camera"] = True
    if args.camera_model != "PINHOLE":
        out["camera_model"] = args.camera_model
    if given:
        out["fixed_poses"] = given
    return out


def refine(rec, model, args, given, **kw):
    """rec.refine with the flags' options; a BA without them said as one line, not a traceback."""
    try:
        return rec.refine(model, **kw, **ba_options(args, given))
    except NotImplementedError as e:
        raise UsageError(f"--ba with --poses/--shared-camera/--camera-model: {e}") from None


def before_save(rec, args):
    """The flags' last steps, in memory and out of core: the frame of --poses (unless `aligned` put it
    there before bundle adjustment; then the given poses exact again if BA moved them), one shared camera
    where BA did not fit one, and the outputs at the original size last."""
    refined = rec.refine_report is not None
    if args.poses and rec.alignment is None:
        rec, _ = aligned(rec, args)
    elif args.poses and refined:
        from vggt3_jax.reconstruction.poses import read_poses

        given, _ = read_poses(args.poses, rec.names)
        moved = max(float(np.abs(rec.extrinsic[i] - g).max() / max(np.abs(g).max(), 1e-12)) for i, g in given.items())
        if moved > 1e-6:  # the report stays the prediction's fit (localize maps the scene's frame by it)
            rec = dataclasses.replace(rec.in_frame(args.poses), alignment=rec.alignment)
            console.say(f"bundle adjustment moved the given poses (by {moved:.2g} relative): aligned to them again")
    if args.shared_camera and not refined:
        rec = rec.with_shared_camera()
        console.say("one camera for all views: the median of the predicted intrinsics (--ba fits one)")
    if args.depth_size == "original":
        rec = rec.at_original_size()
        h, w = rec.predictions["images"].shape[-2:]
        console.say(f"depth, confidences and points resampled to the original image size (up to {w}×{h})")
    return rec


def localized(ext, scene_path: str):
    """(query cameras [n, 3, 4], their frame's description): in the frame of the poses the scene's
    reconstruction was put in (pose_alignment.json beside scene.npz), else the scene's own."""
    import json

    from vggt3_jax.reconstruction.frame import Sim3

    path = os.path.join(os.path.dirname(os.path.abspath(scene_path)), "pose_alignment.json")
    if not os.path.isfile(path):
        return ext, "the scene's world (its first mapping view)"
    with open(path) as f:
        a = json.load(f)
    sim = Sim3(a["scale"], np.asarray(a["rotation"]), np.asarray(a["translation"]))
    return sim.cameras(ext), f"the frame and units of the poses the scene was put in ({a['source']})"


def save_options(args) -> dict:
    """Reconstruction.save's options from the flags."""
    return {"camera_model": args.camera_model, "shared_camera": args.shared_camera}
