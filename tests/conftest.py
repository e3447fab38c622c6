"""Test setup: CPU backend with 8 fake devices and a persistent compilation cache (before any JAX op)."""

import gc
import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
_flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
if "xla_backend_optimization_level" not in _flags:
    from util import TEST_XLA_FLAGS  # why: there

    _flags += " " + TEST_XLA_FLAGS
os.environ["XLA_FLAGS"] = _flags.strip()

# Through the environment, so the command lines the tests start (train.py, infer.py, the multi-host
# workers, the notebook kernel) share the cache: otherwise each subprocess recompiles from scratch.
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ.get("JAX_CC_DIR", os.path.join(tempfile.gettempdir(),
                                                                                    "vggt3_jax_cc"))
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"

import jax  # noqa: E402  (reads the settings above)
import pytest  # noqa: E402
from util import assemble_weights  # noqa: E402


def pytest_xdist_auto_num_workers(config):
    """`-n auto` (pyproject addopts): one worker per core, at most 4 — each worker compiles its own
    programs and holds ~2 GB, so more workers than that only add memory."""
    return max(1, min(4, os.cpu_count() or 1))


@pytest.fixture(autouse=True, scope="module")
def _release_executables():
    """Drop compiled executables after each test module.

    Every loaded XLA:CPU executable holds several memory maps; one process running the whole suite
    reached the kernel's vm.max_map_count (65530), LLVM aborted while loading the next executable,
    and the abort handler pycolmap (glog) installs deadlocked: CI hung instead of failing. Later
    modules reload what they need from the persistent compilation cache.
    """
    yield
    _release()


def _release():
    jax.clear_caches()
    gc.collect()


def _map_count() -> int:
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux
        return 0


@pytest.fixture(autouse=True)
def _bound_memory_maps():
    """Within a module too: release executables before the map count nears vm.max_map_count."""
    yield
    if _map_count() > 40000:
        _release()


@pytest.fixture(scope="session")
def vggt_tiny_weights(tmp_path_factory):
    return assemble_weights("vggt_tiny", str(tmp_path_factory.mktemp("w") / "vggt_tiny.safetensors"))


@pytest.fixture(scope="session")
def vggt_tiny_model(vggt_tiny_weights):
    import vggt3_jax

    return vggt3_jax.load_model(vggt_tiny_weights, config="tiny", progress=False)


@pytest.fixture
def x64():
    """Run a test with 64-bit JAX (float64 parity runs)."""
    prev = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", prev)
