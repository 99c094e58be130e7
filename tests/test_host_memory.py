"""rmjax.host_memory: which malloc settings a process gets, and that they keep freed memory mapped."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

from rmjax import host_memory

ROOT = pathlib.Path(__file__).resolve().parents[1]
HOST_XLA, ANY = host_memory.SETTINGS["host_xla"], host_memory.SETTINGS["any"]

# A worker thread (as XLA's are) allocates, fills and frees a 256 MiB buffer twice; prints the
# page faults of the second fill. Off the main thread glibc serves it from a per-thread arena,
# which falls back to a mapping of its own for a request past its 64 MiB heaps.
REFILL = """
import json, resource, threading
import rmjax, numpy as np
faults = []
def fill_twice():
    for _ in range(2):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        buffer = np.ones(64 << 20, np.float32)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
        del buffer
worker = threading.Thread(target=fill_twice)
worker.start(); worker.join()
print(json.dumps({"faults": faults, "settings": rmjax.host_memory.configure()}))
"""


@pytest.mark.parametrize("platforms, accelerator, expected", [
    (None, False, HOST_XLA),        # nothing installed but jaxlib: XLA runs on the host
    ("", False, HOST_XLA),
    ("cpu", True, HOST_XLA),        # an accelerator installed, but JAX told to use the CPU
    ("CPU,cuda", True, HOST_XLA),
    (None, True, ANY),              # a CUDA plugin or libtpu: the devices hold XLA's buffers
    ("cuda", False, ANY),
    ("tpu,cpu", False, ANY),
])
def test_host_settings_follow_where_xla_allocates(platforms, accelerator, expected):
    assert host_memory.host_settings(platforms, accelerator, "auto") == expected


def test_glibc_choice_sets_nothing_and_a_bad_choice_names_the_variable():
    assert host_memory.host_settings("cpu", False, "glibc") == ()
    with pytest.raises(ValueError, match="RMJAX_HOST_MALLOC='tcmalloc'.*auto, glibc"):
        host_memory.host_settings("cpu", False, "tcmalloc")


def test_for_new_processes_sets_the_variable_inside_only(monkeypatch):
    monkeypatch.setenv(host_memory.CHOICE_VARIABLE, "auto")
    with host_memory.for_new_processes("glibc"):
        assert os.environ[host_memory.CHOICE_VARIABLE] == "glibc"
    assert os.environ[host_memory.CHOICE_VARIABLE] == "auto"
    monkeypatch.delenv(host_memory.CHOICE_VARIABLE)
    with host_memory.for_new_processes("auto"):
        assert os.environ[host_memory.CHOICE_VARIABLE] == "auto"
    assert host_memory.CHOICE_VARIABLE not in os.environ
    with pytest.raises(ValueError, match="RMJAX_HOST_MALLOC='jemalloc'"):
        with host_memory.for_new_processes("jemalloc"):
            pass


def test_the_settings_table_pads_every_host_and_keeps_xla_buffers_on_the_cpu():
    assert dict(ANY) == {host_memory.M_TOP_PAD: 64 << 20}
    assert dict(HOST_XLA) == {host_memory.M_TOP_PAD: 64 << 20, host_memory.M_ARENA_MAX: 1,
                              host_memory.M_MMAP_MAX: 0, host_memory.M_TRIM_THRESHOLD: 2**31 - 1}


def _refill(choice: str) -> dict:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", host_memory.CHOICE_VARIABLE: choice}
    result = subprocess.run([sys.executable, "-c", REFILL], cwd=ROOT, env=env, capture_output=True, text=True,
                            timeout=120, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_import_keeps_a_threads_freed_buffer_mapped():
    """With ``import rmjax``'s settings the second fill reuses the first one's pages (< 5 % of the
    first fill's page faults again); with glibc's defaults it faults them all in anew. (Counts, not
    pages: with transparent huge pages one fault can map 2 MiB.)"""
    kept, glibc = _refill("auto"), _refill("glibc")
    assert [tuple(pair) for pair in kept["settings"]] == list(HOST_XLA) and glibc["settings"] == []
    assert min(kept["faults"][0], glibc["faults"][0]) >= 64                   # the first fill maps fresh memory (>= 128 huge pages)
    assert kept["faults"][1] < 0.05 * kept["faults"][0], kept
    assert glibc["faults"][1] > 0.5 * glibc["faults"][0], glibc
