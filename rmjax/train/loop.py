"""The one training loop of both stages (and of the tests' toy model), with hooks.

A launch script builds its objects and hands them over (Octo's ``scripts/train.py`` over
``train_utils`` / ``train_callbacks``)::

    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        run = setup.make_setup(init_params, rng, config.optim, config.total_steps, mesh, rules)
        result = loop.train(workdir, run, loop.LoopConfig.from_config(config), loss_fn=loss_fn,
                            data=train_iterator, init_state=lambda: ..., prepare=model_batch,
                            evaluate=lambda params: {...}, on_finish=lambda step, state: export(...))

Per step: the next host batch -> ``prepare`` -> sharded -> the jitted train step. Then

* evaluation every ``eval_every`` steps and at the last one (``eval_every=0``: never), through
  the ``evaluate(params) -> metrics`` hook; with ``best_metric`` its params are kept under
  ``best/`` when that metric improves (``Checkpointer.save_best``);
* ``metrics.jsonl`` / TensorBoard every ``log_every`` steps, at every evaluation and at the end;
* a checkpoint every ``checkpoint_every`` steps and at the end (``Checkpointer``); SIGTERM /
  preemption or ``stop_at_step`` save the current step and end the call (``finished=False``);
* ``after_step(step, state)`` (e.g. a test's pause), and once the last step is reached
  ``on_finish(step, state)`` (stage 1: the branch export).

Non-finite guard: a step whose loss, loss terms or gradient norm is NaN/inf applies no update
(``rmjax.train.step``). Before anything is logged, evaluated or saved, the loop reads the
steps' ``finite`` flags: with ``on_non_finite="stop"`` (default) the first bad step ends the run
with ``NonFiniteError`` naming the step and its non-finite terms, after the last good
checkpoint (nothing is saved from then on: no NaN ``best/`` or export); with ``"skip"`` the bad
steps are skipped and counted (``skipped_steps`` in the metrics). The params of a restored
checkpoint and the step-0 params are checked for NaN/inf before the first step.

Re-running on the same ``workdir`` resumes: the newest readable checkpoint restores the state
and the data position (``data.set_state``), and ``init_state()`` is only called without one.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import jax.numpy as jnp

from rmjax.config_dataclass import DictConfig
from rmjax.train import checkpoint, metrics_writer, step
from rmjax.train.setup import Setup
from rmjax.train.state import TrainState
from rmjax.tree import check_finite

NON_FINITE_MODES = ("stop", "skip")


class NonFiniteError(FloatingPointError):
    """A train step produced a NaN or inf loss term or gradient norm (``on_non_finite="stop"``)."""


class DataIterator(Protocol):
    """Host batches with a resumable position (``rmjax.data.pipeline`` iterators)."""

    def __next__(self) -> Any: ...

    def get_state(self) -> dict[str, Any]: ...

    def set_state(self, state: dict[str, Any]) -> None: ...


@dataclasses.dataclass(frozen=True)
class LoopConfig(DictConfig):
    """The loop's top-level config fields (``from_config`` reads them by name).

    Attributes:
      total_steps: optimizer updates of the whole run.  batch_size: global examples per step.
      log_every / eval_every / checkpoint_every: periods in steps (``eval_every=0``: no evaluation).
      keep_checkpoints: regular checkpoints kept.  async_save: write them in the background.
      best_metric / best_mode: an evaluation metric whose best params are kept in ``best/``.
      tensorboard / progress: TensorBoard events and a progress bar besides ``metrics.jsonl``.
      on_non_finite: "stop" (raise at the first non-finite step) or "skip" (skip and count it).
    """

    total_steps: int
    batch_size: int
    log_every: int = 10
    eval_every: int = 0
    checkpoint_every: int = 100
    keep_checkpoints: int = 3
    async_save: bool = True
    best_metric: str | None = None
    best_mode: str = "max"
    tensorboard: bool = True
    progress: bool = True
    on_non_finite: str = "stop"

    def __post_init__(self):
        if self.on_non_finite not in NON_FINITE_MODES:
            raise ValueError(f"config.on_non_finite must be one of {NON_FINITE_MODES}, got {self.on_non_finite!r}")
        for name in ("total_steps", "batch_size", "log_every", "checkpoint_every", "keep_checkpoints"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"config.{name} must be >= 1, got {getattr(self, name)}")
        if int(self.eval_every) < 0:
            raise ValueError(f"config.eval_every must be >= 0 (0: no evaluation), got {self.eval_every}")

    @classmethod
    def from_config(cls, config) -> "LoopConfig":
        """The fields of this class found at the top level of a run's ConfigDict."""
        names = [field.name for field in dataclasses.fields(cls)]
        return cls(**{name: config[name] for name in names if name in config})


@dataclasses.dataclass
class LoopResult:
    """``state`` after the last step run, its ``step``, ``finished`` (False: stopped early) and
    ``skipped_steps`` (non-finite steps skipped by this call, ``on_non_finite="skip"``)."""

    state: TrainState
    step: int
    finished: bool
    skipped_steps: int = 0


class _FiniteGuard:
    """The steps' ``finite`` flags, read on the host only when ``check`` is called (before
    anything is logged or saved), so the loop does not wait for the device every step."""

    def __init__(self, mode: str):
        self.mode = mode
        self.skipped = 0
        self._pending: list[tuple[int, dict[str, Any]]] = []

    def add(self, current_step: int, metrics: dict[str, Any]) -> dict[str, Any]:
        """Keeps the step's metrics for ``check``; returns them without the flag."""
        self._pending.append((current_step, metrics))
        return {name: value for name, value in metrics.items() if name != step.FINITE_METRIC}

    def check(self) -> None:
        """Raises ``NonFiniteError`` (stop) or counts the bad steps (skip) since the last check."""
        pending, self._pending = self._pending, []
        for current_step, metrics in pending:
            if float(metrics[step.FINITE_METRIC]) == 1.0:
                continue
            bad = [name for name, value in metrics.items()
                   if name != step.FINITE_METRIC and not bool(jnp.all(jnp.isfinite(value)))]
            if self.mode == "stop":
                raise NonFiniteError(
                    f"train step {current_step}: non-finite {', '.join(bad)} (first: {bad[0]}); no update was "
                    "applied and nothing was saved after the last good checkpoint. Lower the learning rate, "
                    "check the data, or set --config.on_non_finite=skip to skip such steps")
            self.skipped += 1
            logging.warning("train step %d: non-finite %s; skipped (%d so far)", current_step, ", ".join(bad),
                            self.skipped)


def train(
    workdir: str,
    run: Setup,
    loop_config: LoopConfig,
    *,
    loss_fn: step.LossFn,
    data: DataIterator | Iterator,
    init_state: Callable[[], TrainState],
    prepare: Callable[[Any], Any] = lambda batch: batch,
    evaluate: Callable[[Any], dict[str, Any]] | None = None,
    after_step: Callable[[int, TrainState], None] | None = None,
    on_finish: Callable[[int, TrainState], None] | None = None,
    stop_at_step: int | None = None,
) -> LoopResult:
    """Runs (or resumes) the loop of the module docstring in ``workdir``; call under the mesh.

    Args:
      workdir: the run directory (checkpoints, best, metrics).
      run: mesh, optimizer and shardings (``rmjax.train.setup.make_setup``).
      loop_config: periods and sizes.
      loss_fn: ``(params, batch, rng) -> (loss, metrics)``.
      data: host batches with ``get_state`` / ``set_state`` (the resumable position).
      init_state: the step-0 ``TrainState`` (called only when there is no checkpoint).
      prepare: host batch -> the model's batch (e.g. dropping bookkeeping keys).
      evaluate: ``params -> metrics`` (the evaluation hook; None: no evaluation).
      after_step: ``(step, state)`` after every step.
      on_finish: ``(step, state)`` once the run has reached ``total_steps``.
      stop_at_step: end this call after that step as a preemption would (checkpoint saved).
    """
    config = loop_config
    ckpt = checkpoint.Checkpointer(workdir, save_every=config.checkpoint_every, keep=config.keep_checkpoints,
                                   async_save=config.async_save, best_metric=config.best_metric,
                                   best_mode=config.best_mode)
    restored = ckpt.restore_latest(run.abstract_state())
    if restored is None:
        train_state = init_state()
        check_finite(train_state.params, what=f"the step-0 params of {workdir}")
    else:
        train_state, data_state = restored
        data.set_state(data_state)
        check_finite(train_state.params, what=f"the checkpoint at step {int(train_state.step)} of {workdir}")
    current_step = int(train_state.step)
    logging.info("starting at step %d of %d on mesh %s", current_step, config.total_steps, dict(run.mesh.shape))
    train_step = run.train_step(loss_fn)
    writer = metrics_writer.MetricsWriter(workdir, total_steps=config.total_steps, batch_size=config.batch_size,
                                          resume_step=current_step, tensorboard=config.tensorboard,
                                          progress=config.progress)
    guard = _FiniteGuard(config.on_non_finite)
    finished = True
    try:
        while current_step < config.total_steps:
            batch = step.shard_batch(prepare(next(data)), run.batch_sharding)
            train_state, metrics = train_step(train_state, batch)
            current_step += 1
            metrics = guard.add(current_step, metrics)
            last = current_step == config.total_steps
            evaluated = evaluate is not None and bool(config.eval_every) and (
                current_step % config.eval_every == 0 or last)
            stopping = ckpt.should_stop(current_step) or current_step == stop_at_step
            logged = evaluated or current_step % config.log_every == 0 or last
            if logged or stopping or current_step % config.checkpoint_every == 0:
                guard.check()
            if config.on_non_finite == "skip":
                metrics["skipped_steps"] = guard.skipped
            if evaluated:
                eval_metrics = evaluate(train_state.params)
                if config.best_metric is not None:
                    ckpt.save_best(current_step, train_state.params, eval_metrics)
                metrics = {**metrics, **eval_metrics}
            if logged:
                writer.write(current_step, metrics)
            if stopping:
                ckpt.save(current_step, train_state, data.get_state(), force=True)
                logging.warning("stopping at step %d (preemption request)", current_step)
                finished = False
                break
            ckpt.save(current_step, train_state, data.get_state(), force=last)
            if after_step is not None:
                after_step(current_step, train_state)
    finally:  # a NonFiniteError too: the last good checkpoint's write completes
        ckpt.wait_until_finished()
        ckpt.close()
        writer.close()
    if finished and on_finish is not None:
        on_finish(current_step, train_state)
    return LoopResult(train_state, current_step, finished, guard.skipped)
