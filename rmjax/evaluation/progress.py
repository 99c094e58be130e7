"""The phase-progress alarm: a failure seen as the monitor's own phase going backwards.

A nominal run goes through its task's phases in one order (reach, pick, transport, place); a
drop, a knock or a missed grasp sends the state, and so the predicted phase, back to an earlier
one (the object is no longer held, or no longer where it was). Phases are what the monitor
learns best from few labels, so this alarm needs no failure label at all.

* ``phase_ranks`` orders each task's phases, keyed by its instruction: the mean time (as a
  fraction of the part) at which a phase first appears in the nominal labelled steps (nominal
  episodes whole, failure episodes before their onset) of the calibration split.
* ``regression_runs`` counts, at every step, for how many steps in a row the predicted phase has
  ranked below the highest phase reached so far. A phase is reached once predicted for
  ``HOLD_STEPS`` steps in a row (a one-step flicker does not raise the bar); a phase never seen
  in the task's nominal steps ranks below every other (``UNSEEN_RANK``).
* The alarm fires at t when that count is >= ``regress_steps``, OR'ed with the p_fail k-of-n
  rule; ``rmjax.evaluation.calibration.calibrate`` chooses ``regress_steps`` (or none) together
  with the p_fail rule for the false-alarm budget. ``ProgressState`` is the same count one step
  at a time (the streaming monitor, the orchestrator); ``rebase()`` forgets the phase reached,
  for an orchestrator that resumes a task after a recovery.

Pure NumPy; phases are names of ``rmjax.data.schema.PHASES`` in the ranks (JSON) and indices
into it in ``EpisodePredictions``.
"""

from __future__ import annotations

import collections
from collections.abc import Iterable, Mapping

import numpy as np

from rmjax import metrics
from rmjax.data.schema import PHASE_TO_INDEX, PHASES

HOLD_STEPS = 2
UNSEEN_RANK = -1.0


def phase_ranks(episodes: Iterable[metrics.EpisodePredictions]) -> dict[str, dict[str, float]]:
    """instruction -> {phase name: rank in [0, 1)} over the nominal labelled steps of
    ``episodes`` (each with its ``instruction``; module docstring). ValueError on an episode
    without an instruction."""
    first_seen: dict[str, dict[str, list[float]]] = collections.defaultdict(lambda: collections.defaultdict(list))
    for e in episodes:
        if not e.instruction:
            raise ValueError(f"phase_ranks: episode {e.episode_id!r} has no instruction")
        onset = metrics.failure_onset(e.true_fail, e.label_mask)
        end = len(e.true_phase) if onset is None else onset
        labelled = np.flatnonzero(e.label_mask[:end])
        seen = set()
        for position, step in enumerate(labelled):
            name = PHASES[int(e.true_phase[step])]
            if name not in seen:
                seen.add(name)
                first_seen[e.instruction][name].append(position / len(labelled))
    return {instruction: {name: float(np.mean(times)) for name, times in sorted(by_phase.items())}
            for instruction, by_phase in sorted(first_seen.items())}


def check_ranks(ranks: Mapping[str, Mapping[str, float]], where: str = "phase_ranks") -> None:
    """ValueError naming ``where`` unless ``ranks`` maps instructions to {known phase: finite rank}."""
    if not isinstance(ranks, Mapping) or not ranks:
        raise ValueError(f"{where} must map instructions to {{phase: rank}}, got {ranks!r}")
    for instruction, by_phase in ranks.items():
        if not isinstance(by_phase, Mapping) or not by_phase:
            raise ValueError(f"{where}[{instruction!r}] must be a non-empty {{phase: rank}}, got {by_phase!r}")
        for name, rank in by_phase.items():
            if name not in PHASE_TO_INDEX:
                raise ValueError(f"{where}[{instruction!r}]: unknown phase {name!r} (known: {list(PHASES)})")
            if isinstance(rank, bool) or not isinstance(rank, (int, float)) or not np.isfinite(rank):
                raise ValueError(f"{where}[{instruction!r}][{name!r}] must be a finite number, got {rank!r}")


class ProgressState:
    """``regression_runs`` one step at a time: ``update(phase name) -> int`` (the count at t).

    ``ranks``: {phase name: rank} of one task. ``reset()`` starts a new episode, ``rebase()``
    forgets the phase reached (the count restarts from the next step).
    """

    def __init__(self, ranks: Mapping[str, float], hold_steps: int = HOLD_STEPS):
        if int(hold_steps) != hold_steps or hold_steps < 1:
            raise ValueError(f"ProgressState: hold_steps must be an integer >= 1, got {hold_steps!r}")
        self.ranks, self.hold_steps = dict(ranks), int(hold_steps)
        self.reset()

    def reset(self) -> None:
        self.rebase()
        self._previous, self._held = None, 0

    def rebase(self) -> None:
        self._reached, self._run = -np.inf, 0

    def update(self, phase: str) -> int:
        if phase not in PHASE_TO_INDEX:
            raise ValueError(f"ProgressState.update: unknown phase {phase!r} (known: {list(PHASES)})")
        self._held = self._held + 1 if phase == self._previous else 1
        self._previous = phase
        rank = self.ranks.get(phase, UNSEEN_RANK)
        if self._held >= self.hold_steps:
            self._reached = max(self._reached, rank)
        self._run = self._run + 1 if rank < self._reached else 0
        return self._run


def regression_runs(pred_phase, ranks: Mapping[str, float], hold_steps: int = HOLD_STEPS) -> np.ndarray:
    """int64 [T]: at every step, how many steps in a row the predicted phase (``pred_phase`` [T],
    indices into PHASES) has ranked below the highest phase reached (module docstring)."""
    state = ProgressState(ranks, hold_steps)
    return np.array([state.update(PHASES[int(index)]) for index in np.asarray(pred_phase)], np.int64)
