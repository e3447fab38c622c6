"""The process `infer.py app` runs reconstructions in: one job at a time, one model load per checkpoint.

A separate process, not a thread, so that stopping the server can end a run at once (it is killed) and
then remove its unfinished output: a thread cannot be stopped, and could go on writing after the sweep.
Jobs arrive as dicts on one queue; every change of phase, the result or the error goes back on another
as (session, kind, payload). A run is what `infer.py IMAGES --output DIR --overwrite` does, through the
Python API: load_model, reconstruct, refine / with_intrinsics (bundle adjustment, a known focal length)
and Reconstruction.save (atomic), with the command line's one-line messages for bad input.
"""

from __future__ import annotations

import argparse
import signal
import time
import traceback

from vggt3_jax.checkpoints.names import DEMO_NAME
from vggt3_jax.cli import console
from vggt3_jax.cli.common import check_exec_options, exec_options, user_errors


def run_args(job: dict) -> argparse.Namespace:
    """What console.session and exec_options read of a command's flags."""
    return argparse.Namespace(ttt_steps=str(job.get("ttt_steps", "2")), mesh=None, stream_chunk=None, quiet=False,
                              verbose=False, no_cache=bool(job.get("no_cache")))


def _load(checkpoint: str, size: int | None, cache: dict, say):
    """load_model once per checkpoint for the life of the process -> (model, its input size)."""
    import vggt3_jax

    if checkpoint not in cache:
        say(f"loading {checkpoint}")
        t = time.perf_counter()
        model = vggt3_jax.load_model(checkpoint)
        console.loaded(checkpoint, model, time.perf_counter() - t)
        cache[checkpoint] = model
    model = cache[checkpoint]
    return model, size or model.config.dino.img_size  # the model's own size unless --size


def _cameras(rec, model, ba: bool, focal_px: float | None, say):
    """As infer.py --ba / --focal-px: bundle adjustment (the known focal fixed), or the focal alone."""
    from vggt3_jax.reconstruction.intrinsics import from_focal

    K = from_focal(focal_px, rec.frames) if focal_px is not None else None
    if ba and len(rec.frames) >= 2:
        say("bundle adjustment")
        return rec.refine(model, intrinsics=K)
    if ba:
        say("bundle adjustment needs at least 2 views: skipped")
    return rec if K is None else rec.with_intrinsics(K)


def run_job(job: dict, cache: dict, say) -> dict:
    """One reconstruction into job['output'] (replaced whole, atomically); -> what the page shows of it."""
    import vggt3_jax
    from vggt3_jax.data import list_inputs

    opts = exec_options(run_args(job), progress=False)
    files, _ = list_inputs(job["files"])
    checkpoint = job.get("checkpoint") or DEMO_NAME
    model, size = _load(checkpoint, job.get("size"), cache, say)
    check_exec_options(opts, model)
    say(f"reconstructing {len(files)} file(s) at {size} px (the first run of a size compiles)")
    rec = vggt3_jax.reconstruct(model, files, opts, mode=job.get("mode", "crop"), fps=float(job.get("fps", 1.0)),
                                size=size)
    rec = _cameras(rec, model, bool(job.get("ba")), job.get("focal_px"), say)
    say("saving")
    conf = float(job.get("conf_percentile", 50.0))
    summary = rec.save(job["output"], conf_percentile=conf, overwrite=True)
    return dict(views=list(rec.names), points=int(summary["points"]), refined=rec.cameras_before_ba is not None,
                conf_percentile=conf, warning=console.DEMO_WARNING if checkpoint == DEMO_NAME else None)


def _message(e: BaseException) -> str:
    return "; ".join(line.strip() for line in str(e).splitlines() if line.strip()) or type(e).__name__


def worker_main(jobs, events) -> None:
    """The process' loop: jobs until None. Ctrl-C in the terminal reaches the whole process group; the
    server decides when this process ends (it kills it), so SIGINT is ignored here."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cache: dict = {}
    while (job := jobs.get()) is not None:
        sid = job["session"]

        def say(text, sid=sid):
            events.put((sid, "phase", text))

        t = time.perf_counter()
        try:
            with console.session(run_args(job)):
                result = run_job(job, cache, say)
            events.put((sid, "done", dict(result, seconds=round(time.perf_counter() - t, 1))))
        except user_errors() as e:  # bad input: the one line the command line would print
            events.put((sid, "error", _message(e)))
        except Exception as e:  # a bug: said in the page and on the server's console; the worker goes on
            traceback.print_exc()
            events.put((sid, "error", f"internal error: {type(e).__name__}: {_message(e)}"))
