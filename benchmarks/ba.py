"""Camera accuracy without / with bundle adjustment / with BA and the known intrinsics, on the real posed
sets of ../shared/data (DTU scan65, Middlebury templeRing, the DeepVideoMVS HoloLens clip).

    python benchmarks/ba.py [--checkpoint demo] [--sets dtu temple hololens] [--out benchmarks/results/ba.md]

Prints (and writes) a markdown table: ATE (RMSE of Sim(3)-aligned camera centres, in the set's units),
the mean rotation error of all view pairs' relative poses (deg), mAA(30) (%), and the BA report.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
DATA = os.path.abspath(os.path.join(HERE, "..", "..", "shared", "data"))


def dtu():
    from vggt3_jax.data.converters import decompose_projection

    root = os.path.join(DATA, "dtu_scan65_idr")
    cams = np.load(os.path.join(root, "cameras.npz"))
    paths = sorted(glob.glob(os.path.join(root, "image", "*.png")))
    Ks, exts = zip(*(decompose_projection(cams[f"world_mat_{int(os.path.basename(p)[:-4])}"]) for p in paths))
    return paths, np.stack(Ks), np.stack(exts), "mm"


def temple():
    root = os.path.join(DATA, "middlebury_templeRing")
    lines = [ln.split() for ln in open(os.path.join(root, "templeR_par.txt")).read().splitlines()[1:] if ln.strip()]
    lines.sort(key=lambda f: f[0])
    v = np.array([[float(x) for x in f[1:]] for f in lines])
    ext = np.concatenate([v[:, 9:18].reshape(-1, 3, 3), v[:, 18:21, None]], axis=2)
    return [os.path.join(root, f[0]) for f in lines], v[:, :9].reshape(-1, 3, 3), ext, "m"


def hololens():
    root = os.path.join(DATA, "dvmvs_hololens_000")
    sel = [ln.split() for ln in open(os.path.join(root, "frames_clip_0-29.txt")) if ln.strip()]
    c2w = np.loadtxt(os.path.join(root, "poses_all.txt")).reshape(-1, 4, 4)[[int(s[1]) for s in sel]]
    K = np.loadtxt(os.path.join(root, "K.txt"))
    return [os.path.join(root, "images", s[0]) for s in sel], np.tile(K, (len(sel), 1, 1)), \
        np.linalg.inv(c2w)[:, :3], "m"


SETS = {"dtu": dtu, "temple": temple, "hololens": hololens}


def scores(ext, gt_ext) -> dict:
    from vggt3_jax.eval import metrics

    r_err, _ = metrics.relative_pose_errors(np.asarray(ext, np.float64), gt_ext)
    return {"ate": metrics.ate(np.asarray(ext, np.float64), gt_ext), "rot": float(np.mean(r_err)),
            "maa30": 100 * metrics.mean_average_accuracy(np.asarray(ext, np.float64), gt_ext, 30)}


def run_set(model, name: str) -> list[dict]:
    from vggt3_jax import reconstruct
    from vggt3_jax.reconstruction.ba.refine import refine

    paths, gt_K, gt_ext, unit = SETS[name]()
    rec = reconstruct(model, paths)
    rows = [{"set": name, "unit": unit, "variant": "no BA", "views": len(paths), **scores(rec.extrinsic, gt_ext)}]
    for variant, kw in (("BA", {}), ("BA + known K", {"intrinsics": gt_K})):
        t = time.time()
        new, rep = refine(rec, **kw)
        rows.append({"set": name, "unit": unit, "variant": variant, "views": len(paths),
                     **scores(new.extrinsic, gt_ext), "refined": len(rep.refined), "tracks": rep.tracks,
                     "reproj": (rep.reproj_before_px, rep.reproj_after_px), "seconds": time.time() - t})
    return rows


def table(rows: list[dict]) -> str:
    out = ["| set | views | variant | ATE | mean rot. err (deg) | mAA(30) % | views refined | tracks | "
           "reproj. px before → after |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        extra = (f"{r['refined']} | {r['tracks']} | {r['reproj'][0]:.2f} → {r['reproj'][1]:.2f}"
                 if "refined" in r else "– | – | –")
        out.append(f"| {r['set']} | {r['views']} | {r['variant']} | {r['ate']:.4g} {r['unit']} | {r['rot']:.2f} | "
                   f"{r['maa30']:.1f} | {extra} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    if not os.path.isdir(DATA):
        print(f"skipped: {DATA} not found (the real posed sets live in the shared data folder)")
        return 0
    import pycolmap

    import vggt3_jax

    pycolmap.logging.minloglevel = 2  # bundle adjustment's progress lines
    model = vggt3_jax.load_model(args.checkpoint, progress=False)
    rows = [r for name in args.sets for r in run_set(model, name)]
    text = (f"checkpoint `{args.checkpoint}` ({model.config.name}, {model.config.dino.img_size} px)\n\n"
            + table(rows))
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
