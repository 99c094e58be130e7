"""glibc malloc settings for rmjax's processes, set once by ``import rmjax`` (``configure``).

Two costs measured on the 2-core CPU machines (docs/results/study/retrained_2026-12-23/):

* XLA:CPU runs each jitted call with one temporary buffer (~0.4 GB for a RoboMonitor SFT step
  of ``configs/monitor.py:small``), allocated by an XLA worker thread. Such a thread allocates
  from a malloc arena of its own, whose heaps hold at most 64 MiB, and glibc serves a larger
  request there with a fresh ``mmap`` that it unmaps on ``free``, whatever ``M_MMAP_MAX`` says:
  every step faulted in and zeroed its temporaries anew (162 k page faults per RoboMonitor step,
  a quarter of the process's CPU in the kernel).
* A tf.data pipeline allocates and frees several ~1 MB tensors per example; at glibc's default
  128 KiB top pad each freed one went back to the system and the next faulted in fresh zeroed
  pages (5.0 M page faults in two validation passes, 0.32 M with a 64 MiB pad).

So ``configure`` sets (``mallopt``, ``SETTINGS``)::

  any host                  M_TOP_PAD 64 MiB: heaps grow and shrink in steps of 64 MiB
  XLA on the host CPU       also M_ARENA_MAX 1 (every thread allocates from the main heap, which
                            grows without a cap), M_MMAP_MAX 0 (no chunk gets a mapping of its
                            own) and M_TRIM_THRESHOLD 2 GiB - 1 (freed memory stays mapped for
                            the next step): the process keeps its peak heap, its RSS does not
                            shrink between steps

An arena setting reaches only the threads that have not allocated yet, so it must come before
the JAX backend starts its thread pool: hence at import (importing ``jax`` or ``tensorflow``
first is fine). Where XLA's buffers live on an accelerator (an installed ``jax_plugins`` entry
point such as CUDA's, ``libtpu``, or ``JAX_PLATFORMS`` naming another platform first) one arena
could serialise a many-threaded input pipeline, so only the pad is set there.
``RMJAX_HOST_MALLOC=glibc`` leaves glibc's defaults (the benchmarks' reference); another C
library is left alone.

  configure()                                     once per process (``import rmjax``)
  host_settings(platforms, accelerator, choice)   the settings that applies, as (name, value)
  for_new_processes(choice)                       context: ``RMJAX_HOST_MALLOC`` for the processes
                                                  started inside (this one's settings stay)
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import importlib.metadata
import importlib.util
import logging
import os

CHOICE_VARIABLE = "RMJAX_HOST_MALLOC"   # "auto" (the default) or "glibc" (glibc's defaults)
CHOICES = ("auto", "glibc")
# mallopt's parameters (glibc's malloc.h).
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_MAX, M_ARENA_MAX = -1, -2, -4, -8
PARAMETER_NAMES = {M_TRIM_THRESHOLD: "M_TRIM_THRESHOLD", M_TOP_PAD: "M_TOP_PAD", M_MMAP_MAX: "M_MMAP_MAX",
                   M_ARENA_MAX: "M_ARENA_MAX"}
HEAP_TOP_PAD = 64 << 20
KEEP_FREED = 2**31 - 1   # the largest trim threshold mallopt takes (an int)
SETTINGS = {
    "any": ((M_TOP_PAD, HEAP_TOP_PAD),),
    "host_xla": ((M_TOP_PAD, HEAP_TOP_PAD), (M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, KEEP_FREED)),
}


def host_settings(platforms: str | None, accelerator: bool, choice: str) -> tuple[tuple[int, int], ...]:
    """The ``(mallopt parameter, value)`` pairs for a process whose ``JAX_PLATFORMS`` is
    ``platforms`` (None or "" when unset), with an accelerator plugin installed or not, under
    ``RMJAX_HOST_MALLOC`` = ``choice``."""
    if choice not in CHOICES:
        raise ValueError(f"{CHOICE_VARIABLE}={choice!r}: expected one of {', '.join(CHOICES)}")
    if choice == "glibc":
        return ()
    first_platform = (platforms or "").split(",")[0].strip().lower()
    host_xla = first_platform == "cpu" or (not first_platform and not accelerator)
    return SETTINGS["host_xla" if host_xla else "any"]


def _accelerator_installed() -> bool:
    return bool(importlib.metadata.entry_points(group="jax_plugins")) or importlib.util.find_spec("libtpu") is not None


@functools.cache
def configure() -> tuple[tuple[int, int], ...]:
    """Applies ``host_settings`` for this process once (a no-op off glibc); returns the pairs set."""
    settings = host_settings(os.environ.get("JAX_PLATFORMS"), _accelerator_installed(),
                             os.environ.get(CHOICE_VARIABLE, "auto").strip().lower() or "auto")
    if not settings:
        return ()
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return ()
    if not hasattr(libc, "gnu_get_libc_version"):   # another C library: its mallopt differs
        return ()
    applied = tuple((parameter, value) for parameter, value in settings if libc.mallopt(parameter, value))
    if len(applied) < len(settings):
        failed = [PARAMETER_NAMES[parameter] for parameter, value in settings if (parameter, value) not in applied]
        logging.warning("mallopt(%s) failed: glibc's defaults stay for those", ", ".join(failed))
    return applied


@contextlib.contextmanager
def for_new_processes(choice: str):
    """``RMJAX_HOST_MALLOC`` = ``choice`` inside the block, read by the ``import rmjax`` of the
    processes started there (e.g. a ``spawn`` pool); this process's settings do not change."""
    host_settings(None, False, choice)   # a bad choice fails here, not in the child
    previous = os.environ.get(CHOICE_VARIABLE)
    os.environ[CHOICE_VARIABLE] = choice
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(CHOICE_VARIABLE, None)
        else:
            os.environ[CHOICE_VARIABLE] = previous
