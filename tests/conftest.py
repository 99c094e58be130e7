"""Test-wide environment. Runs before any test module imports JAX, TF or torch."""

import os

# 8 simulated CPU devices for the mesh tests; single-device tests use jax.devices()[:1].
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
# Torch is 70-700x slower on this machine with more than one thread.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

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
