"""What the three command lines (infer.py, eval.py, train.py) share: run options and error handling
(what they print and the compilation cache: vggt3_jax.cli.console).

A user error (a bad path, image, checkpoint, argument or scene) ends with one line on stderr naming the
culprit and what was expected and exit code 2; Ctrl-C ends with one line and exit code 130. Outputs
are staged (vggt3_jax.io.atomic), so neither leaves partial files. VGGT3_DEBUG=1 shows the traceback.
"""

from __future__ import annotations

import os
import signal
import sys
import warnings

from vggt3_jax.cli import console
from vggt3_jax.config.options import INFER_TTT_STEPS, TTT_STEP_CHOICES


class UsageError(ValueError):
    """A command-line argument that cannot work (reported in one line)."""


def add_run_args(p, *, checkpoint_help: str, checkpoint_required: bool = False, fits: bool = True):
    """The model and execution options every command that runs the network takes (fits: the command
    fits fast weights, so it takes --ttt-steps; localization only queries a fitted scene)."""
    from vggt3_jax.config import MIXERS

    p.add_argument("--checkpoint", help=checkpoint_help, required=checkpoint_required)
    p.add_argument("--config", help="preset name or JSON file (as load_model takes it)")
    p.add_argument("--mixer", choices=MIXERS, help="global mixer (softmax_entropy: VGGT with entropy-scaled "
                                                   "attention; the checkpoint must fit it)")
    if fits:
        p.add_argument("--ttt-steps", default=str(INFER_TTT_STEPS), choices=TTT_STEP_CHOICES,
                       help=f"TTT inner steps (default {INFER_TTT_STEPS}, the official inference setting)")
    p.add_argument("--mesh", help="shard views over devices: V (views) or DxV (data×views), e.g. 8 or 1x8")
    p.add_argument("--stream-chunk", metavar="N|auto",
                   help="stream views through the device(s) N at a time; auto: as many as fit the free memory")
    console.add_console_args(p)


def parse_chunk(text: str | None):
    """--stream-chunk: None, a positive view count or 'auto'."""
    if text is None or text == "auto":
        return text
    if not text.isdigit() or int(text) < 1:
        raise UsageError(f"--stream-chunk {text}: expected a positive number of views or 'auto'")
    return int(text)


def parse_mesh(spec: str | None):
    if not spec:
        return None
    from vggt3_jax.parallel import mesh_from_spec

    return mesh_from_spec(spec)  # a bad spec: a ValueError naming --mesh, reported as one line


def parse_steps(text: str):
    return text if text == "auto" else int(text)


def exec_options(args, **override):
    """The one ExecOptions of a command, from its parsed flags (each bad value named by its flag)."""
    from vggt3_jax.config.options import ExecOptions

    kw = dict(mesh=parse_mesh(args.mesh), stream_chunk=parse_chunk(args.stream_chunk), progress=console.progress())
    if hasattr(args, "ttt_steps"):
        kw["ttt_steps"] = parse_steps(args.ttt_steps)
    return ExecOptions(**(kw | override))


def check_exec_options(opts, model) -> None:
    """The option rules that need the model, as a flag-named line, right after the model is loaded."""
    cfg = model.config
    if opts.stream_chunk is not None and not cfg.is_ttt:
        raise UsageError(f"--stream-chunk needs a VGG-T³ (TTT) model; {cfg.name!r} is a {cfg.mixer.kind!r} "
                         "model, which attends over all views at once: drop --stream-chunk (or use --mesh)")


def with_mixer(model, mixer: str | None, source: str):
    """The model under another softmax variant (they share every tensor); a TTT/softmax mismatch is an error."""
    if not mixer or mixer == model.config.mixer.kind:
        return model
    kind = "vggt3" if model.config.is_ttt else "vggt"
    if (mixer == "ttt") != (kind == "vggt3"):
        raise UsageError(f"--mixer {mixer} does not fit the {kind} checkpoint {source}")
    import dataclasses

    return model.with_config(model.config.replace(mixer=dataclasses.replace(model.config.mixer, kind=mixer)))


def user_errors() -> tuple:
    from vggt3_jax.checkpoints.convert import CheckpointMismatchError
    from vggt3_jax.data.images import InputError

    return (InputError, UsageError, CheckpointMismatchError, FileNotFoundError, FileExistsError, ImportError,
            ValueError, MemoryError)


def run_command(fn, args, extra_errors: tuple = (), interrupted: str = "nothing was written") -> int:
    """fn(args) -> exit code, with the shared one-line error reporting (`interrupted`: what Ctrl-C left)."""
    from vggt3_jax.io.atomic import DISK_ERRNOS, INTERRUPTED, install_interrupt_handler, raise_if_interrupted

    previous = install_interrupt_handler()
    fmt = warnings.formatwarning
    warnings.formatwarning = lambda msg, *a, **k: f"warning: {msg}\n"  # one line, no source excerpt
    try:
        with warnings.catch_warnings(), console.session(args):
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            code = fn(args)
            raise_if_interrupted()  # an interrupt some library swallowed still ends the run as one
            return code
    except KeyboardInterrupt:  # staged outputs were removed on the way up
        _exit_interrupted(interrupted)
    except (*user_errors(), *extra_errors, OSError) as e:
        if INTERRUPTED.is_set():  # a library turned the interrupt into an error of its own
            _exit_interrupted(interrupted)
        if isinstance(e, OSError) and not isinstance(e, (*user_errors(), *extra_errors)) \
                and e.errno not in DISK_ERRNOS:
            raise
        if os.environ.get("VGGT3_DEBUG"):
            raise
        text = _disk_line(e, interrupted) if isinstance(e, OSError) and e.errno in DISK_ERRNOS else str(e)
        print("error: " + "; ".join(line.strip() for line in text.splitlines() if line.strip()), file=sys.stderr)
        return 2
    except BaseException:
        if INTERRUPTED.is_set():  # e.g. orbax's restore thread, interrupted mid-read, raised its own error
            _exit_interrupted(interrupted)
        raise
    finally:
        warnings.formatwarning = fmt
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _disk_line(e: OSError, left: str) -> str:
    where = f" writing {e.filename}" if e.filename else ""
    return (f"{e.strerror or os.strerror(e.errno)}{where}: free space (or pick an output folder on another disk) "
            f"and run the command again ({left})")


def _exit_interrupted(what: str):
    from vggt3_jax.io.atomic import exit_code, interrupted_line, quiet_stderr

    quiet_stderr()  # (the SIGINT handler already has) library threads still unwinding print nothing more
    interrupted_line(f"interrupted: {what}")
    os._exit(exit_code())  # not a normal exit: tearing down XLA's threads mid-compile can segfault (exit -11)
