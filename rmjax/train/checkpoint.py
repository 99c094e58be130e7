"""Checkpoints that survive being killed: orbax ``CheckpointManager`` with resume and fallback.

Layout under a run's ``workdir``::

    checkpoints/<step>/state/   TrainState (params, opt_state, step, rng), sharded arrays
    checkpoints/<step>/data/    data-iterator position, JSON
    checkpoints_corrupt/<step>  a latest checkpoint that failed to restore, moved aside
    best/<step>/params/         params of the best evaluation so far (``save_best``), only one
    best/<step>/metrics         the evaluation metrics that made it best (orbax metadata)

* Saves are asynchronous (``save`` returns once the arrays are copied off the devices; the
  write finishes in the background) every ``save_every`` steps, keeping the last ``keep``.
  An interrupted write stays in an orbax tmp directory, is never listed as a step and is
  removed when the next run opens the directory.
* ``restore_latest`` restores the newest step into an abstract, sharded target (each host
  reads only its shards). A step whose files are damaged raises during restore: it is moved
  to ``checkpoints_corrupt/`` with a warning and the previous step is tried. A target whose
  shapes differ from the checkpoint's is a config error and raises instead (never discards).
  Detected: missing or truncated files, and any changed byte in an item's files: each step
  carries ``checksums.json`` (``rmjax.train.checksums``: CRC32C of every file under
  ``state/`` and ``data/``; orbax keeps no checksums of array data), written by process 0 once
  the hosts have written their shards and before orbax commits the step (one read of the step
  per save, in the background thread), and checked by process 0 before restoring (one read per
  restore; every host gets the verdict). A step without ``checksums.json`` (saved by an older
  rmjax) restores with a warning. Not covered: orbax's own step files ``_CHECKPOINT_METADATA``
  and ``commit_success.txt``, which orbax rewrites at commit.
* Preemption: single-process, a SIGTERM handler sets a flag that ``should_stop`` reports, the
  loop then saves (``force=True``), waits and exits 0. Multi-process, ``should_stop`` asks
  orbax's ``reached_preemption`` (JAX's preemption sync service, which owns SIGTERM there), so
  every host stops at the same step.
* Best tracking (stage 2): a second manager under ``best/`` with ``max_to_keep=1`` and orbax's
  ``best_fn`` on the stored metrics; ``save_best`` writes only when the metric improves on the
  best stored so far (read back from disk on resume), so it costs one params write per record.
  Only params are kept there: the best checkpoint is for export/evaluation, resume uses
  ``checkpoints/``. Checksummed like the regular steps; ``restore_best`` moves a damaged best
  step to ``best_corrupt/`` with a warning and returns None (no earlier best is kept).

No pickle anywhere: orbax StandardSave/StandardRestore (arrays) and JSON. The workdir may be a
URI (``gs://bucket/run``): it reaches orbax intact as an ``epath.Path`` (``rmjax.paths.as_path``),
and moving a step aside and its checksums go through epath too.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
from jax.experimental import multihost_utils

from rmjax import paths
from rmjax import tree as param_tree
from rmjax.train import checksums
from rmjax.train.state import TrainState

STATE_ITEM = "state"
DATA_ITEM = "data"
PARAMS_ITEM = "params"
CHECKPOINTS_DIR = "checkpoints"
CORRUPT_DIR = "checkpoints_corrupt"
BEST_DIR = "best"
# Orbax rewrites these step-level files at commit, after the checksums are written.
ORBAX_STEP_FILES = ("_CHECKPOINT_METADATA", "commit_success.txt")
STEP_KINDS = (CHECKPOINTS_DIR, BEST_DIR)


def parse_step_dir(path: str | os.PathLike) -> tuple[str, str, int] | None:
    """``(workdir, "checkpoints" or "best", step)`` of a step directory ``WORKDIR/checkpoints/<step>``
    or ``WORKDIR/best/<step>``; None for any other path. Only the path is read."""
    step_dir = paths.as_path(path)
    name, kind = step_dir.name, step_dir.parent.name
    if name.isdigit() and kind in STEP_KINDS:
        return str(step_dir.parent.parent), kind, int(name)
    return None


def stored_steps(workdir: str | os.PathLike, kind: str = BEST_DIR) -> list[int]:
    """The steps stored under ``WORKDIR/<kind>/`` (``parse_step_dir``), sorted; [] without that
    directory. Only the paths are read."""
    directory = paths.as_path(workdir) / kind
    if not directory.is_dir():
        return []
    return sorted(parsed[2] for parsed in map(parse_step_dir, directory.iterdir()) if parsed is not None)


class Checkpointer:
    """Save / resume / best-tracking for one run directory.

    Args:
      workdir: the run directory (a local path or a URI ``rmjax.paths.as_path`` accepts, e.g. gs://).
      save_every: save period in steps (``save`` with ``force=False`` skips other steps).
      keep: number of regular checkpoints kept (older ones deleted).
      async_save: write in the background (default True).
      best_metric: name of an evaluation metric to track in ``best/`` (None: no tracking).
      best_mode: ``"max"`` or ``"min"``: which direction of ``best_metric`` is better.
      handle_sigterm: install the single-process SIGTERM handler (default True).
    """

    def __init__(
        self,
        workdir: str | os.PathLike,
        *,
        save_every: int,
        keep: int = 3,
        async_save: bool = True,
        best_metric: str | None = None,
        best_mode: str = "max",
        handle_sigterm: bool = True,
    ):
        if save_every <= 0 or keep <= 0:
            raise ValueError(f"save_every={save_every} and keep={keep} must be positive")
        if best_mode not in ("max", "min"):
            raise ValueError(f"best_mode must be 'max' or 'min', got {best_mode!r}")
        self.save_every = save_every
        workdir = paths.as_path(workdir, "workdir")  # absolute when local: orbax refuses relative paths
        self.directory = workdir / CHECKPOINTS_DIR
        self.corrupt_directory = workdir / CORRUPT_DIR
        self._async_save = async_save
        self._checksums = _StepChecksums(self.directory)
        self.best_directory = workdir / BEST_DIR
        self._best_checksums = _StepChecksums(self.best_directory)
        self._manager = ocp.CheckpointManager(
            self.directory,
            item_handlers={
                STATE_ITEM: ocp.StandardCheckpointHandler(),
                DATA_ITEM: ocp.JsonCheckpointHandler(),
            },
            options=ocp.CheckpointManagerOptions(
                max_to_keep=keep,
                enable_async_checkpointing=True,  # async_save=False waits after each save
                async_options=ocp.AsyncOptions(post_finalization_callback=self._checksums),
                cleanup_tmp_directories=True,  # writes interrupted by a kill
            ),
        )
        self.best_metric = best_metric
        self.best_mode = best_mode
        self._best_manager = None
        if best_metric is not None:
            self._best_manager = ocp.CheckpointManager(
                self.best_directory,
                item_handlers={PARAMS_ITEM: ocp.StandardCheckpointHandler()},
                options=ocp.CheckpointManagerOptions(
                    max_to_keep=1,
                    best_fn=lambda metrics: float(metrics[best_metric]),
                    best_mode=best_mode,
                    keep_checkpoints_without_metrics=False,
                    enable_async_checkpointing=True,
                    async_options=ocp.AsyncOptions(post_finalization_callback=self._best_checksums),
                ),
            )
        self._best = self._stored_best() if self._best_manager is not None else None
        self._stop_requested = False
        self._previous_sigterm_handler = None
        in_main_thread = threading.current_thread() is threading.main_thread()
        if handle_sigterm and jax.process_count() == 1 and in_main_thread:
            self._previous_sigterm_handler = signal.signal(signal.SIGTERM, self._on_sigterm)

    # -- preemption ---------------------------------------------------------------------------

    def _on_sigterm(self, signum, frame):
        del frame
        logging.warning("received signal %d: saving a checkpoint and stopping", signum)
        self._stop_requested = True

    def should_stop(self, step: int) -> bool:
        """True when the run was asked to stop (SIGTERM / preemption); same on every host."""
        if jax.process_count() > 1:
            return self._manager.reached_preemption(step)
        return self._stop_requested

    # -- regular checkpoints ------------------------------------------------------------------

    def save(
        self, step: int, state: TrainState, data_state: dict[str, Any], *, force: bool = False
    ) -> bool:
        """Saves ``state`` and the JSON ``data_state`` at ``step`` if due (or ``force``).

        Returns whether a save started. Safe to call every step.
        """
        # The period is decided here, not by orbax (whose policy also saves the first step).
        if not (force or step % self.save_every == 0) or step in self._manager.all_steps():
            return False
        saved = self._checksummed_save(
            self._manager,
            self._checksums,
            step,
            args=ocp.args.Composite(
                **{
                    STATE_ITEM: ocp.args.StandardSave(state),
                    DATA_ITEM: ocp.args.JsonSave(dict(data_state)),
                }
            ),
        )
        if saved:
            logging.info("checkpoint: saving step %d to %s", step, self.directory)
        return saved

    def _checksummed_save(self, manager, step_checksums: _StepChecksums, step: int, **save_kwargs) -> bool:
        """``manager.save(step, force=True, ...)``; orbax's callback then writes ``checksums.json``."""
        manager.wait_until_finished()  # orbax waits for the previous save anyway; its callback is done
        step_checksums.step = step
        saved = manager.save(step, force=True, **save_kwargs)
        if not self._async_save:
            manager.wait_until_finished()
        return saved

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def restore_latest(self, target: TrainState) -> tuple[TrainState, dict[str, Any]] | None:
        """Restores the newest readable checkpoint, or returns None when there is none.

        Args:
          target: the abstract state (``state.abstract_train_state``: ShapeDtypeStructs with
            shardings), so every host reads only its shards.
        Returns:
          ``(state, data_state)`` or None.
        """
        self._manager.wait_until_finished()
        for step in sorted(self._manager.all_steps(), reverse=True):
            damage = self._damage(self.directory, step)
            if damage is not None:
                self._fall_back(step, damage)
                continue
            self._check_shapes(step, target)
            try:
                restored = self._manager.restore(
                    step,
                    args=ocp.args.Composite(
                        **{
                            STATE_ITEM: ocp.args.StandardRestore(target),
                            DATA_ITEM: ocp.args.JsonRestore(),
                        }
                    ),
                )
            except Exception as error:  # noqa: BLE001 - any read failure means a damaged step
                self._fall_back(step, f"{type(error).__name__}: {str(error)[:300]}")
                continue
            logging.info("checkpoint: resumed from step %d in %s", step, self.directory)
            return restored[STATE_ITEM], dict(restored[DATA_ITEM])
        return None

    def _check_shapes(self, step: int, target: TrainState) -> None:
        """Raises ValueError when the stored tree does not fit ``target`` (a config change)."""
        try:
            stored = param_tree.shapes(self._manager.item_metadata(step)[STATE_ITEM])
        except Exception:  # noqa: BLE001 - unreadable metadata is a damaged step: restore reports it
            return
        param_tree.check_fits(
            param_tree.shapes(target), stored,
            source=f"checkpoint {self.directory}/{step} does not fit the model/optimizer of this config "
                   "(changed config? use a new workdir)")

    def restore_params(self, step: int, params_target):
        """The params of the TrainState saved at ``step``, restored into ``params_target``
        (``ShapeDtypeStruct``s with shardings); only the params are read.

        Raises FileNotFoundError naming the saved steps when ``step`` is not one of them,
        ValueError naming the file when the step differs from its ``checksums.json``, and
        ValueError with the mismatch report when the saved params differ from the target in
        shape or dtype.
        """
        self._manager.wait_until_finished()
        if step not in self._manager.all_steps():
            raise FileNotFoundError(f"{self.directory} has no checkpoint at step {step}; saved steps: "
                                    f"{sorted(self._manager.all_steps())}")
        if (damage := self._damage(self.directory, step)) is not None:
            raise ValueError(f"checkpoint {self.directory}/{step} is damaged ({damage})")
        saved = self._manager.item_metadata(step)[STATE_ITEM]
        if "params" not in saved:
            raise ValueError(f"{self.directory}/{step}/{STATE_ITEM} holds no params (keys {sorted(saved)})")
        param_tree.check_fits(param_tree.signatures(params_target), param_tree.signatures(saved["params"]),
                              source=f"{self.directory}/{step}: the saved params do not match the model",
                              what="dtype(shape)")
        # Every other leaf of the state is restored as the saved metadata says, then dropped.
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        target = {key: params_target if key == "params" else jax.tree.map(
            lambda leaf: jax.ShapeDtypeStruct(tuple(leaf.shape), leaf.dtype, sharding=device), value)
            for key, value in saved.items()}
        restored = self._manager.restore(step, args=ocp.args.Composite(
            **{STATE_ITEM: ocp.args.StandardRestore(target)}))
        return restored[STATE_ITEM]["params"]

    def _damage(self, directory: epath.Path, step: int) -> str | None:
        """What ``directory/<step>/checksums.json`` finds changed; None when intact or unchecksummed.

        Process 0 reads the step's files once; every host gets its verdict.
        """
        damage = None
        if jax.process_index() == 0:
            step_dir = directory / str(step)
            try:
                manifest = checksums.read_manifest(step_dir)
                if manifest is not None:
                    mismatch = checksums.first_mismatch(step_dir, manifest)
                    damage = mismatch and f"checksum mismatch: {mismatch}"
                else:
                    logging.warning("checkpoint %s has no %s (saved by an older rmjax): restoring it unchecked",
                                    step_dir, checksums.MANIFEST_FILE)
            except ValueError as error:
                damage = str(error)
        if jax.process_count() > 1:
            damaged = bool(multihost_utils.broadcast_one_to_all(np.int32(damage is not None)))
            damage = damage or ("process 0 found a checksum mismatch" if damaged else None)
        return damage

    def _fall_back(self, step: int, reason: str) -> None:
        logging.warning(
            "checkpoint step %d in %s could not be restored (%s); moving it to %s "
            "and falling back to the previous checkpoint",
            step, self.directory, reason, self.corrupt_directory,
        )
        self._move_aside(self._manager, self.directory, self.corrupt_directory, step)

    @staticmethod
    def _move_aside(manager, directory: epath.Path, corrupt_directory: epath.Path, step: int) -> None:
        if jax.process_index() == 0:
            corrupt_directory.mkdir(parents=True, exist_ok=True)
            (directory / str(step)).rename(corrupt_directory / f"{step}-{int(time.time())}")
        if jax.process_count() > 1:
            multihost_utils.sync_global_devices(f"rmjax_checkpoint_move_aside_{step}")
        manager.reload()

    # -- best checkpoint ----------------------------------------------------------------------

    def best_value(self) -> float | None:
        """The tracked metric of the best checkpoint so far (None when there is none)."""
        if self._best_manager is None:
            raise ValueError("Checkpointer was built without best_metric")
        return self._best

    def _stored_best(self) -> float | None:
        best_step = self._best_manager.best_step()
        if best_step is None:
            return None
        return float(self._best_manager.metrics(best_step)[self.best_metric])

    def save_best(self, step: int, params, metrics: dict[str, Any]) -> bool:
        """Keeps ``params`` under ``best/`` if ``metrics[best_metric]`` beats the best so far."""
        if self._best_manager is None:
            raise ValueError("Checkpointer was built without best_metric")
        if self.best_metric not in metrics:
            raise KeyError(f"save_best: metrics have no {self.best_metric!r} (got {sorted(metrics)})")
        value = float(np.asarray(metrics[self.best_metric]))
        if not np.isfinite(value):
            logging.warning(
                "save_best: %s=%s at step %d is not finite; skipped", self.best_metric, value, step
            )
            return False
        if self._best is not None:
            improved = value > self._best if self.best_mode == "max" else value < self._best
            if not improved:
                return False
        if step in self._best_manager.all_steps():
            return False
        logging.info("checkpoint: new best %s=%.6g at step %d", self.best_metric, value, step)
        saved = self._checksummed_save(
            self._best_manager,
            self._best_checksums,
            step,
            args=ocp.args.Composite(**{PARAMS_ITEM: ocp.args.StandardSave(params)}),
            metrics={name: float(np.asarray(v)) for name, v in metrics.items()},
        )
        if saved:
            self._best = value
        return saved

    def restore_best(self, params_target) -> tuple[int, Any] | None:
        """``(step, params)`` of the best checkpoint, restored into ``params_target``."""
        if self._best_manager is None:
            raise ValueError("Checkpointer was built without best_metric")
        self._best_manager.wait_until_finished()
        best_step = self._best_manager.best_step()
        if best_step is None:
            return None
        damage = self._damage(self.best_directory, best_step)
        if damage is not None:
            corrupt = self.best_directory.parent / (BEST_DIR + "_corrupt")
            logging.warning("best checkpoint step %d could not be restored (%s); moving it to %s "
                            "(no earlier best is kept)", best_step, damage, corrupt)
            self._move_aside(self._best_manager, self.best_directory, corrupt, best_step)
            self._best = None
            return None
        restored = self._best_manager.restore(
            best_step,
            args=ocp.args.Composite(**{PARAMS_ITEM: ocp.args.StandardRestore(params_target)}),
        )
        return best_step, restored[PARAMS_ITEM]

    # -- lifetime -----------------------------------------------------------------------------

    def wait_until_finished(self) -> None:
        """Blocks until background writes are committed (call before exiting)."""
        self._manager.wait_until_finished()
        if self._best_manager is not None:
            self._best_manager.wait_until_finished()

    def close(self) -> None:
        """Finishes pending writes and restores the previous SIGTERM handler."""
        if self._previous_sigterm_handler is not None:
            signal.signal(signal.SIGTERM, self._previous_sigterm_handler)
            self._previous_sigterm_handler = None
        self._manager.close()
        if self._best_manager is not None:
            self._best_manager.close()


class _StepChecksums:
    """Orbax's post-finalization callback: writes ``checksums.json`` into the step being committed.

    Orbax calls it (without arguments, in its save thread, on every host) once all hosts have
    written their files and before it renames ``<step>.orbax-checkpoint-tmp`` to ``<step>``, so
    the manifest commits with the step. ``step`` is set by ``Checkpointer._checksummed_save``
    while no save is in flight (orbax runs one save at a time per manager).
    """

    def __init__(self, directory: epath.Path):
        self.directory = directory
        self.step: int | None = None

    def __call__(self) -> None:
        if jax.process_index() != 0:
            return
        final = self.directory / str(self.step)
        temporary = self.directory / (str(self.step) + ocp.path.atomicity.TMP_DIR_SUFFIX)
        step_dir = temporary if temporary.is_dir() else final
        checksums.write_manifest(step_dir, checksums.compute_manifest(step_dir, exclude=ORBAX_STEP_FILES))
