"""`run`: one call of the network, whichever way it runs, its per-view outputs to the caller's sink."""

from __future__ import annotations

from vggt3_jax import parallel
from vggt3_jax.config.options import ExecOptions
from vggt3_jax.runtime.budget import choose_chunk
from vggt3_jax.runtime.core import apply_in_memory, check_call, prepare, validate_images
from vggt3_jax.runtime.sinks import Clipped, MemorySink
from vggt3_jax.runtime.streaming import stream

CAMERA_KEYS = ("pose_enc", "pose_enc_list")  # a few floats per view: returned, never sunk


def run(model, mode: str, images, options: ExecOptions | None = None, *, view_mask=None, query_points=None,
        scene=None, sink=None, stats: dict | None = None, internals: bool = False, **exec_kw):
    """One call -> (predictions, padding dropped, with `images`; extras).

    options / exec_kw: the call's `ExecOptions` (built and checked here, once). stream_chunk "auto" is
    resolved by `budget.choose_chunk`. sink: receives every per-view output (not the camera ones) as
    it is produced, and the returned predictions hold `sink.arrays()`; default a `MemorySink`, so an
    in-memory call returns its device (or sharded) arrays as they are. stats (streaming) receives
    `stream_chunk`, `peak_device_bytes` (compiled memory analysis of the steps run) and `host_offload`.
    """
    opts = ExecOptions.build(options, **exec_kw)
    check_call(model, mode, opts, query_points)
    images = validate_images(images, model.config.patch_size)
    call = dict(view_mask=view_mask, scene=scene, internals=internals, query_points=query_points)
    chunk = choose_chunk(model, mode, images, opts, **call) if opts.stream_chunk == "auto" else opts.stream_chunk
    if stats is not None:
        stats["stream_chunk"] = chunk
    prep = prepare(model, mode, images, opts, stream_chunk=chunk, **call)
    s = prep.num_views
    out = Clipped(MemorySink() if sink is None else sink, s)
    if chunk is not None:
        preds, extras = stream(model, mode, prep.inputs, chunk, prep.opts, opts.mesh, stats, out, opts.host_offload,
                               progress=opts.progress)
    else:
        preds, extras = apply_in_memory(model, mode, prep, opts.mesh)
        dense = {k: v for k, v in preds.items() if k not in CAMERA_KEYS and not isinstance(v, list)}
        if sink is not None:  # a caller's sink gets host arrays
            dense = parallel.gather(dense)
        for k, v in dense.items():
            out.put(k, 0, v)
        preds = {k: v for k, v in preds.items() if k not in dense}
    preds = parallel.drop_padding(preds, s) | out.arrays()
    if "layers" in extras:
        extras["layers"] = {i: t[:, :s] for i, t in extras["layers"].items()}
    if "cam_tokens" in extras:  # query: [mapping; query] tokens, the query part padded
        s_map = 0 if prep.inputs.map_cam_tokens is None else prep.inputs.map_cam_tokens.shape[1]
        extras["cam_tokens"] = extras["cam_tokens"][:, :s_map + s]
    if mode == "map":
        extras["ttt_steps"] = prep.opts.ttt_steps
    preds["images"] = prep.images
    return preds, extras
