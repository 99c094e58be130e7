"""Test-wide environment. Runs before any test module imports JAX, TF or torch."""

import atexit
import os
import shutil
import tempfile

# 8 simulated CPU devices for the mesh tests; single-device tests use jax.devices()[:1]. The
# tests' tiny programs are compile-bound: LLVM at -O0 compiles them faster than it saves in
# running them (2026-12-20, 2 cores: test_monitor_model.py 69 -> 40 s, test_monitor_train.py
# 80 -> 54 s). Launcher subprocesses inherit the flags, so a test's runs compile alike.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8 --xla_backend_optimization_level=0")
# Torch is 70-700x slower on this machine with more than one thread.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

# One persistent XLA compilation cache per test process (each pytest-xdist worker has its own),
# inherited by the launcher subprocesses the tests start: the many tests and subprocesses that
# compile the same tiny programs compile them once. A fresh directory each time, so nothing
# compiled by another jax version or checkout is ever reused.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _XLA_CACHE = tempfile.mkdtemp(prefix="rmjax-test-xla-cache-")
    atexit.register(shutil.rmtree, _XLA_CACHE, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _XLA_CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def _single_threaded_torch():
    try:
        import torch
    except ImportError:
        yield
        return
    torch.set_num_threads(1)
    yield


def pytest_collection_modifyitems(config, items):
    """Test files holding a ``slow`` test run first (in collection order otherwise, and each
    file's own order unchanged): pytest-xdist hands files to its workers in this order, so the
    long ones start early instead of being the tail of the run (longest-first scheduling)."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)
