"""What the command lines say: phases with their times, progress bars, the `vggt3_jax` logger, the
device line, the loud warnings, and JAX's persistent compilation cache.

Default: phase lines and results on stdout; progress bars, warnings and errors on stderr. -v adds the
logger's INFO lines; -q leaves only the final line and errors. Every setting is put back when the
command ends (main() may run in a notebook or a test).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import sys
import warnings

LOGGER = "vggt3_jax"
MIN_COMPILE_SECS = 0.1  # programs that took this long to compile are cached (the tiny models' included)
BIG_MODEL = 300_000_000  # parameters: a 1B-class model, hours on a CPU backend
CACHE_FOLDER = os.path.join("vggt3_jax", "jax_cache")  # under XDG_CACHE_HOME (default ~/.cache)
# JAX's own compile events (jax._src.dispatch): top-level tracing, lowering, XLA compile or cache read
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_state = {"quiet": False}


def add_console_args(p, cache: bool = True) -> None:
    """-v / -q (and --no-cache where the command compiles) on one parser."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("-v", "--verbose", action="store_true", help="also the library's log lines (INFO)")
    g.add_argument("-q", "--quiet", action="store_true",
                   help="only the final line and errors: no phases, progress bars or warnings")
    if cache:
        p.add_argument("--no-cache", action="store_true",
                       help="no persistent compilation cache (default: JAX_COMPILATION_CACHE_DIR if set, else "
                            f"$XDG_CACHE_HOME/{CACHE_FOLDER}, ~/.cache/{CACHE_FOLDER} without XDG_CACHE_HOME)")


def quiet() -> bool:
    return _state["quiet"]


def progress() -> bool:
    """Whether progress bars are shown (the library's `progress` flags)."""
    return not _state["quiet"]


def say(line: str) -> None:
    """A phase or result line on stdout (not with -q), written around any progress bar."""
    if not _state["quiet"]:
        final(line)


def final(line: str) -> None:
    """The command's last line: printed with -q too."""
    from tqdm import tqdm

    tqdm.write(line, file=sys.stdout)
    sys.stdout.flush()


def warn(line: str) -> None:
    logging.getLogger(LOGGER).warning(line)


def bar(iterable, **kw):
    """A tqdm bar over iterable (cleared when done), not with -q."""
    from tqdm import tqdm

    return tqdm(iterable, disable=not progress(), leave=False, **kw)


def loaded(name: str, model, seconds: float) -> None:
    """'loaded NAME (config, 1.6 M parameters) in 2.1 s', and the CPU warning for a 1B-class model."""
    say(f"loaded {name} ({model.config.name}, {count(model.num_params())} parameters) in {seconds:.1f} s")
    check_backend(model, name)


class _Handler(logging.Handler):
    """Log records as lines on stderr, written around progress bars ("warning: ..." from WARNING up)."""

    def emit(self, record):
        from tqdm import tqdm

        try:
            prefix = f"{record.levelname.lower()}: " if record.levelno >= logging.WARNING else ""
            tqdm.write(prefix + self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001  (logging's own rule: a failing handler never raises)
            self.handleError(record)


@contextlib.contextmanager
def session(args):
    """The console of one command: logger level and handler, -q, the compilation cache; all restored after."""
    q, verbose = bool(getattr(args, "quiet", False)), bool(getattr(args, "verbose", False))
    log = logging.getLogger(LOGGER)
    saved = (_state["quiet"], log.level, log.propagate)
    handler = _Handler()
    log.addHandler(handler)
    log.setLevel(logging.ERROR if q else logging.INFO if verbose else logging.WARNING)
    log.propagate = False  # a notebook's or pytest's root handler would print every line twice
    _state["quiet"] = q
    if q:
        warnings.simplefilter("ignore")  # inside run_command's catch_warnings: restored with it
    restore = use_cache(not args.no_cache) if hasattr(args, "no_cache") else None
    try:
        yield
    finally:
        if restore:
            restore()
        log.removeHandler(handler)
        _state["quiet"], level, log.propagate = saved
        log.setLevel(level)


def default_cache_dir(environ=None) -> str:
    environ = os.environ if environ is None else environ
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, CACHE_FOLDER)


def use_cache(enabled: bool, environ=None):
    """JAX's persistent compilation cache on — in the folder the user chose (JAX_COMPILATION_CACHE_DIR,
    jax.config) or `default_cache_dir()`, programs compiled in MIN_COMPILE_SECS or more unless
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS says otherwise — or off. -> a function restoring the settings."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    environ = os.environ if environ is None else environ
    names = ("jax_enable_compilation_cache", "jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    before = {n: getattr(jax.config, n) for n in names}
    if not enabled:
        jax.config.update("jax_enable_compilation_cache", False)
    else:
        if not before["jax_compilation_cache_dir"]:  # JAX reads JAX_COMPILATION_CACHE_DIR into it
            jax.config.update("jax_compilation_cache_dir", default_cache_dir(environ))
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in environ:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    changed = {n: v for n, v in before.items() if getattr(jax.config, n) != v}
    if changed:
        compilation_cache.reset_cache()  # JAX opens the cache once: the next compile reads the new settings

    def restore():
        for n, v in changed.items():
            jax.config.update(n, v)
        if changed:
            compilation_cache.reset_cache()

    return restore


@dataclasses.dataclass
class Compiles:
    """JAX compilation in a span of time: seconds (tracing, lowering, XLA compile or cache read),
    programs compiled or read, and how many of them the persistent cache held."""

    seconds: float = 0.0
    programs: int = 0
    cached: int = 0


@contextlib.contextmanager
def compiling():
    """-> the Compiles of the block, counted from JAX's compile events (jax.monitoring) while it runs."""
    import jax.monitoring

    out = Compiles()

    def on_duration(event: str, seconds: float, **_):
        if event in _COMPILE_EVENTS:
            out.seconds += seconds
            out.programs += event == _COMPILE_EVENTS[-1]

    def on_event(event: str, **_):
        out.cached += event == _CACHE_HIT

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    jax.monitoring.register_event_listener(on_event)
    try:
        yield out
    finally:
        for unregister, fn in ((jax.monitoring.unregister_event_duration_listener, on_duration),
                               (jax.monitoring.unregister_event_listener, on_event)):
            with contextlib.suppress(AssertionError, ValueError):  # gone if someone cleared JAX's listeners
                unregister(fn)


def ran_line(what: str, seconds: float, c: Compiles) -> str:
    """'compiled + ran 8 views in 31.2 s (compiling 28.0 s: 9 programs, 9 from the cache)'."""
    if not c.programs:
        return f"ran {what} in {seconds:.1f} s (compiled already)"
    cached = f", {c.cached} from the cache" if c.cached else ""
    return (f"compiled + ran {what} in {seconds:.1f} s (compiling {c.seconds:.1f} s: {c.programs} "
            f"program{'s' if c.programs != 1 else ''}{cached})")


def device() -> str:
    """'cpu (1 × cpu)', 'gpu (8 × NVIDIA H100 80GB HBM3)': the backend, device count and kind."""
    import jax

    return f"{jax.default_backend()} ({jax.device_count()} × {jax.devices()[0].device_kind})"


def count(n: int) -> str:
    return f"{n / 1e9:.2f} B" if n >= 1e9 else f"{n / 1e6:.1f} M"


def check_backend(model, name: str) -> None:
    """A warning when a 1B-class model runs on the CPU backend."""
    import jax

    n = model.num_params()
    if n > BIG_MODEL and jax.default_backend() == "cpu":
        warn(f"{name} ({count(n)} parameters) runs on the CPU backend (JAX found no GPU or TPU): expect "
             "minutes per view; install JAX for your accelerator (pip install -e '.[cuda12]' or '.[tpu]')")


DEMO_WARNING = ("the demo model is a 6 MB toy trained on synthetic rooms, not a model for real photos: its "
                "cameras and depth for your images mean nothing; pass a real checkpoint, --checkpoint "
                "facebook/VGGT-1B (VGGT) or --checkpoint nvidia/vgg-ttt (VGG-T³)")
