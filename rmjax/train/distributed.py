"""Multi-process start-up: ``jax.distributed.initialize`` when (and only when) needed.

Call ``maybe_initialize_distributed()`` first thing in a launch script's ``main``, before
anything touches a device. Launch recipes: ``docs/launching.md``.

How the processes are found, first match wins:
1. Explicit: ``JAX_COORDINATOR_ADDRESS`` (host:port), ``JAX_NUM_PROCESSES``,
   ``JAX_PROCESS_ID`` (and optionally ``JAX_LOCAL_DEVICE_IDS=0,1,...``).
2. SLURM with ``SLURM_NTASKS`` > 1 (``srun``): JAX's SLURM detection finds the coordinator
   and ranks. With one task per node JAX would give each process only GPU ``SLURM_LOCALID``,
   so then every GPU of the node (``SLURM_GPUS_ON_NODE``, else ``CUDA_VISIBLE_DEVICES``) is
   passed as ``local_device_ids``.
3. A multi-host Cloud TPU slice (``TPU_WORKER_HOSTNAMES`` lists more than one worker):
   ``jax.distributed.initialize()`` auto-detects everything.
4. ``RMJAX_DISTRIBUTED=1``: ``jax.distributed.initialize()`` with JAX's own cluster detection.
Otherwise (one process) nothing happens. ``RMJAX_DISTRIBUTED=0`` forces single-process.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Mapping

import jax


def _slurm_tasks_per_node(env: Mapping[str, str]) -> int | None:
    """``SLURM_NTASKS_PER_NODE`` or the first count of ``SLURM_TASKS_PER_NODE`` ("2(x4),1")."""
    if env.get("SLURM_NTASKS_PER_NODE"):
        return int(env["SLURM_NTASKS_PER_NODE"])
    match = re.match(r"(\d+)", env.get("SLURM_TASKS_PER_NODE", ""))
    return int(match.group(1)) if match else None


def _slurm_node_device_ids(env: Mapping[str, str]) -> list[int] | None:
    if env.get("SLURM_GPUS_ON_NODE"):
        return list(range(int(env["SLURM_GPUS_ON_NODE"])))
    visible = env.get("CUDA_VISIBLE_DEVICES", "")
    if visible:
        return list(range(len(visible.split(","))))
    return None


def distributed_arguments(env: Mapping[str, str]) -> dict | None:
    """The ``jax.distributed.initialize`` kwargs for ``env``, or None for single-process."""
    forced = env.get("RMJAX_DISTRIBUTED", "")
    if forced == "0":
        return None
    if env.get("JAX_COORDINATOR_ADDRESS"):
        missing = [name for name in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if not env.get(name)]
        if missing:
            raise ValueError(f"JAX_COORDINATOR_ADDRESS is set but {missing} are not")
        arguments = {
            "coordinator_address": env["JAX_COORDINATOR_ADDRESS"],
            "num_processes": int(env["JAX_NUM_PROCESSES"]),
            "process_id": int(env["JAX_PROCESS_ID"]),
        }
        if env.get("JAX_LOCAL_DEVICE_IDS"):
            arguments["local_device_ids"] = [int(i) for i in env["JAX_LOCAL_DEVICE_IDS"].split(",")]
        return arguments
    if int(env.get("SLURM_NTASKS", "1")) > 1 and env.get("SLURM_JOB_ID"):
        arguments = {}
        if _slurm_tasks_per_node(env) == 1:
            device_ids = _slurm_node_device_ids(env)
            if device_ids is not None:
                arguments["local_device_ids"] = device_ids
        return arguments
    tpu_workers = [host for host in env.get("TPU_WORKER_HOSTNAMES", "").split(",") if host]
    if forced == "1" or len(tpu_workers) > 1:
        return {}
    return None


def maybe_initialize_distributed(env: Mapping[str, str] | None = None) -> bool:
    """Initialises JAX's multi-process runtime when the environment is multi-process.

    Returns True when ``jax.distributed.initialize`` was called.
    """
    arguments = distributed_arguments(os.environ if env is None else env)
    if arguments is None:
        return False
    if jax.distributed.is_initialized():
        return True
    logging.info("jax.distributed.initialize(%s)", arguments)
    jax.distributed.initialize(**arguments)
    logging.info(
        "process %d of %d, %d local / %d global devices",
        jax.process_index(), jax.process_count(), jax.local_device_count(), jax.device_count(),
    )
    return True
