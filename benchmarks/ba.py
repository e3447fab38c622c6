"""Camera accuracy without / with refinement (`--ba`) / with it and the known intrinsics / COLMAP alone
(pycolmap's incremental mapping of the same images, no model), on the real posed sets of ../shared/data
(DTU scan65, Middlebury templeRing, the DeepVideoMVS HoloLens clip).

    python benchmarks/ba.py [--checkpoint demo] [--sets dtu temple hololens] [--colmap-runs 3]
                            [--out benchmarks/results/ba.md]

Prints (and writes) a markdown table per set and variant: views registered, ATE (RMSE of Sim(3)-aligned
camera centres of the views that have a camera, in the set's units), the mean rotation error of all view
pairs' relative poses (deg) and mAA(30) (%) over ALL view pairs — a pair with a view COLMAP alone did not
register counts as a 180° error (no camera to give) — and the refinement's path, criterion and report.
COLMAP alone maps the same features and matches once per seed (0 .. --colmap-runs − 1): its mapper can
converge to different models from different seeds, so one run is no baseline.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import tempfile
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


def scores(ext, gt_ext, has=None) -> dict:
    """ATE over the views with a camera (`has`, default all); rotation error and mAA(30) over all pairs,
    those with a view without a camera at 180°."""
    from vggt3_jax.eval import metrics

    ext, has = np.asarray(ext, np.float64), np.ones(len(gt_ext), bool) if has is None else np.asarray(has)
    r_err, t_err = metrics.relative_pose_errors(ext, gt_ext)
    i, j = np.triu_indices(len(gt_ext), 1)
    missing = ~(has[i] & has[j])
    r_err, err = np.where(missing, 180.0, r_err), np.where(missing, 180.0, np.maximum(r_err, t_err))
    return {"ate": metrics.ate(ext[has], gt_ext[has]) if has.sum() >= 3 else float("nan"),
            "rot": float(np.mean(r_err)), "maa30": 100 * float(np.mean([(err < t).mean() for t in range(1, 31)])),
            "registered": int(has.sum())}


def colmap_alone(paths, seeds=(0,)) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """pycolmap's own pipeline on the images, default options: SIFT, exhaustive matching, incremental
    mapping, the mapping once per seed (its RANSAC's: COLMAP's default seed is random, and its runs can
    converge to different models) -> per seed (camera-from-world [S, 3, 4] (identity where not
    registered), registered [S], seconds: the shared features and matches included)."""
    import pycolmap

    from vggt3_jax.reconstruction.ba.database import native_quiet

    t, out = time.time(), []
    with tempfile.TemporaryDirectory(prefix="colmap_alone_") as tmp:
        names = []
        for k, p in enumerate(paths):
            names.append(f"{k:06d}{os.path.splitext(p)[1]}")
            os.symlink(os.path.abspath(p), os.path.join(tmp, names[-1]))
        db = os.path.join(tmp, "database.db")
        with native_quiet():
            pycolmap.extract_features(db, tmp, image_names=names, device=pycolmap.Device.cpu)
            pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
        shared = time.time() - t
        for seed in seeds:
            t = time.time()
            ext, has = np.tile(np.eye(4)[:3], (len(paths), 1, 1)), np.zeros(len(paths), bool)
            opts = pycolmap.IncrementalPipelineOptions()
            opts.random_seed = seed
            sparse = os.path.join(tmp, f"sparse{seed}")
            os.makedirs(sparse)
            with native_quiet():
                models = pycolmap.incremental_mapping(db, tmp, sparse, opts)
            if models:
                best = max(models.values(), key=lambda m: m.num_reg_images())
                for image_id in best.reg_image_ids():
                    k = int(best.images[image_id].name[:6])
                    ext[k], has[k] = best.images[image_id].cam_from_world().matrix(), True
            out.append((ext, has, shared + time.time() - t))
    return out


def run_set(model, name: str, colmap_runs: int = 3) -> list[dict]:
    from vggt3_jax import reconstruct
    from vggt3_jax.reconstruction.ba.refine import refine

    paths, gt_K, gt_ext, unit = SETS[name]()
    rec = reconstruct(model, paths)
    base = {"set": name, "unit": unit, "views": len(paths)}
    rows = [{**base, "variant": "no BA", **scores(rec.extrinsic, gt_ext)}]
    for variant, kw in (("BA", {}), ("BA + known K", {"intrinsics": gt_K})):
        new, rep = refine(rec, **kw)
        has = np.isin(np.arange(len(paths)), [rec.names.index(n) for n in rep.refined])
        rows.append({**base, "variant": variant, **scores(new.extrinsic, gt_ext), "registered": int(has.sum()),
                     "report": rep, "seconds": rep.seconds})
    for seed, (ext, has, seconds) in enumerate(colmap_alone(paths, range(colmap_runs))):
        rows.append({**base, "variant": f"COLMAP alone, seed {seed}", **scores(ext, gt_ext, has), "seconds": seconds})
    return rows


def table(rows: list[dict]) -> str:
    out = ["| set | variant | views registered | ATE | mean rot. err (deg) | mAA(30) % | path (criterion) | "
           "pairs verified | tracks | reproj. px before → after | s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        rep = r.get("report")
        extra = "– | – | – | –"
        if rep is not None:
            crit = rep.criterion.get("agreeing_pairs")
            why = f"{rep.path} ({100 * crit:.0f} % agree)" if crit is not None else rep.path
            extra = (f"{why} | {rep.pairs_verified} / {rep.pairs_matched} | {rep.tracks} | "
                     f"{rep.reproj_before_px:.2f} → {rep.reproj_after_px:.2f}")
        secs = f"{r['seconds']:.0f}" if "seconds" in r else "–"
        out.append(f"| {r['set']} | {r['variant']} | {r['registered']} / {r['views']} | {r['ate']:.4g} {r['unit']} | "
                   f"{r['rot']:.2f} | {r['maa30']:.1f} | {extra} | {secs} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    ap.add_argument("--colmap-runs", type=int, default=3, help="COLMAP alone's mapping from this many seeds")
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    if not os.path.isdir(DATA):
        print(f"skipped: {DATA} not found (the real posed sets live in the shared data folder)")
        return 0
    import pycolmap

    import vggt3_jax

    pycolmap.logging.minloglevel = 2  # bundle adjustment's progress lines
    t = time.time()
    model = vggt3_jax.load_model(args.checkpoint, progress=False)
    rows = [r for name in args.sets for r in run_set(model, name, args.colmap_runs)]
    text = (f"checkpoint `{args.checkpoint}` ({model.config.name}, {model.config.dino.img_size} px), pycolmap "
            f"{pycolmap.__version__}, {time.time() - t:.0f} s in all\n\n" + table(rows))
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
