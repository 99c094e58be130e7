"""What checkpoint checksums cost: ms per MB, and a save's time relative to orbax's alone.

Reference, measured in the same process: the same state saved by a plain orbax
``CheckpointManager`` (no checksums). Reported: ``checksums.compute_manifest`` and
``checksums.first_mismatch`` in ms/MB of the step's files, and the wall time of
``Checkpointer.save`` + ``wait_until_finished`` (which computes the manifest before the commit)
over the reference's (a ratio near 1 means checksums are cheap next to writing the step).

  OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python benchmarks/checkpoint_checksums.py [--mb 256] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import orbax.checkpoint as ocp  # noqa: E402

from rmjax.train import checkpoint, checksums  # noqa: E402


def make_state(megabytes: int) -> dict:
    """Eight float32 arrays totalling ``megabytes`` MiB of random values (incompressible)."""
    rows = megabytes * (1 << 20) // (8 * 4 * 1024)
    rng = np.random.default_rng(0)
    return {f"layer_{i}": jax.device_put(rng.standard_normal((rows, 1024), np.float32)) for i in range(8)}


def plain_orbax_save(directory: str, step: int, state: dict) -> float:
    manager = ocp.CheckpointManager(directory, item_handlers={"state": ocp.StandardCheckpointHandler()})
    start = time.perf_counter()
    manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state)), force=True)
    manager.wait_until_finished()
    seconds = time.perf_counter() - start
    manager.close()
    return seconds


def checksummed_save(workdir: str, step: int, state: dict) -> float:
    ckpt = checkpoint.Checkpointer(workdir, save_every=1, keep=1, handle_sigterm=False)
    start = time.perf_counter()
    ckpt.save(step, state, {"next_batch": step}, force=True)
    ckpt.wait_until_finished()
    seconds = time.perf_counter() - start
    ckpt.close()
    return seconds


def directory_megabytes(directory: str) -> float:
    return sum(os.path.getsize(os.path.join(root, name))
               for root, _, names in os.walk(directory) for name in names) / (1 << 20)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mb", type=int, default=256, help="size of the saved state in MiB")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    state = make_state(args.mb)
    plain, ours, manifest_ms, verify_ms = [], [], [], []
    with tempfile.TemporaryDirectory() as root:
        for repeat in range(args.repeats):
            plain.append(plain_orbax_save(os.path.join(root, "plain"), repeat, state))
            ours.append(checksummed_save(os.path.join(root, "ours"), repeat, state))
            step_dir = os.path.join(root, "ours", "checkpoints", str(repeat))
            size_mb = directory_megabytes(step_dir)
            start = time.perf_counter()
            manifest = checksums.compute_manifest(step_dir, exclude=checkpoint.ORBAX_STEP_FILES)
            manifest_ms.append((time.perf_counter() - start) * 1e3 / size_mb)
            start = time.perf_counter()
            assert checksums.first_mismatch(step_dir, manifest) is None
            verify_ms.append((time.perf_counter() - start) * 1e3 / size_mb)
    print(f"state {args.mb} MiB, step directory {size_mb:.1f} MiB, best of {args.repeats}")
    print(f"compute_manifest: {min(manifest_ms):.3f} ms/MB   first_mismatch: {min(verify_ms):.3f} ms/MB")
    print(f"save + wait: plain orbax {min(plain):.3f} s, Checkpointer with checksums {min(ours):.3f} s, "
          f"ratio {min(ours) / min(plain):.3f}")


if __name__ == "__main__":
    main()
