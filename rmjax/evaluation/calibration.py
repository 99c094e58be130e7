"""The alarm a robot acts on (k of n steps over a p_fail threshold), chosen on the validation split.

The rule. An ``AlarmRule(threshold, k, n)`` raises an alarm at step t when at least k of the
last n steps (t-n+1 .. t) have ``p_fail >= threshold``. At the start of an episode, where
fewer than n steps exist, the window is the t + 1 steps seen so far (the missing steps count
as below the threshold), so no alarm is possible before step k - 1. Equivalently the alarm
at t is ``score[t] >= threshold`` for the debounced score ``score[t]`` = the k-th largest
p_fail of that window (-inf while it holds fewer than k steps): ``debounced_scores``.
``alarm_sequence`` applies it to a whole episode, ``AlarmState`` one step at a time (the
streaming monitor); k = n = 1 is the plain ``p_fail >= threshold``. The failure-detection
metrics (detection, delay, false alarms) are ``rmjax.metrics.failure_detection`` over these
alarm sequences.

The calibration (``calibrate``, on the VALIDATION split only). For every (k, n) of a small
grid, the nominal validation episodes give a split-conformal threshold: with m nominal
episodes and ``M_i`` = the largest debounced score of episode i, sorted ascending, and
j = ceil((m + 1)(1 - alpha)), the threshold just above ``M_(j)`` gives

    P(a new nominal episode raises any alarm) <= (m + 1 - j) / (m + 1) <= alpha

(``conformal_bound``) when the validation's nominal episodes and the new one are exchangeable
(for example i.i.d. runs of the same tasks, policy, cameras and monitor); the bound is
marginal over the draw of the validation set. alpha is ``target_false_alarms_per_episode``.
The threshold is then raised (over the next order statistics; raising it keeps the bound)
until the validation's false alarms per nominal episode (rising edges, the metric's count,
which is >= the indicator) are within the same budget. If m is too small for alpha
(j > m), the threshold goes just above the largest ``M_i`` (no validation false alarm),
the bound is 1 / (m + 1) and ``meets_target`` is False. Among the grid, the (k, n) with the
highest validation failure-detection recall wins (ties: the smaller mean delay, then the
fewer false alarms, then the smaller n and k). The bound holds for each candidate; since
the choice looks at the same validation set, the bound for the chosen one is (union bound)
``conformal_bound_over_grid`` = min(1, number of candidates x bound) (the (k, n) grid, times the
regress_steps options of the phase-progress alarm and the options of the stillness alarm below).

A held-out calibration split (``conformal_episodes``: nominal runs no choice has seen, e.g. the
benchmark's ``calibration`` corpus) takes over the thresholds: every candidate's conformal
threshold (and the raise to the budget) comes from its nominal episodes instead, and the
validation split measures each candidate's recall, delay and false alarms at that threshold; a
candidate is feasible where its false alarms are within the budget on both. The choice among the
candidates is as above, so the bounds are as above too (each candidate's; the union over the
grid for the chosen one), but on more nominal runs than a validation split holds (80 against 20
in the study, where on 80 new nominal runs the points chosen on validation alone raised 0.175
false alarms per episode on average for a budget of 0.1, and these 0.10 by construction;
``docs/results/study/held_out_calibration_2026-12-24``). ``num_nominal_episodes`` then counts the held-out episodes,
``threshold_on`` names them and ``held_out`` holds the chosen point's false alarms there.

The phase-progress alarm (``rmjax.evaluation.progress``). With ``phase_ranks`` (instruction ->
phase order, from the same validation split's nominal labels), every candidate of the grid is
tried alone and OR'ed with "the predicted phase ranked below the highest phase reached for
``regress_steps`` steps in a row" for each ``regress_steps`` of ``DEFAULT_REGRESS_GRID``: the
progress alarm enters the conformal scores as +inf at the steps where it fires (an episode it
fires in cannot be kept quiet by any threshold), so the bound above holds for the OR'ed rule
as long as the threshold is finite; a candidate whose progress alarm alone exceeds the budget
on the validation split is infeasible and never chosen. The chosen point then holds
``progress`` = {regress_steps, hold_steps, phase_ranks} (absent: the p_fail rule alone), and
``episode_alarms`` / ``AlarmState`` apply both parts.

The stillness alarm (``rmjax.evaluation.motion``) enters the same way where the episodes carry
their frame changes: "the input frames changed by <= tolerance for ``still_steps`` steps in a
row", for each (tolerance, still_steps) of ``DEFAULT_STILL_GRID`` and none, crossed with the
progress options; the chosen point then holds ``stillness`` = {still_steps, tolerance}.
``choose_motion_gate`` repeats the choice under each motion gate of ``DEFAULT_COMMAND_GRID``
(``motion.gate``: a frame behind no arm command at all, or one below ``min_command``, is never
still; the episodes' ``arm_command``, or the orchestrator's own commands) and keeps the best,
whose gate is ``stillness.min_command``.

The same machinery chooses two more rules. ``calibrate_completion``: when a task is declared
done (p_comp >= threshold for ``steps`` steps in a row, the k = n rule over p_comp), with
"done before the first completed step" as the false alarm; and, over ``episodes_cut_at_events``,
an alarm calibrated on closed-loop shadow trials (``rmjax.orchestrator.scoring``).

Pure NumPy over per-episode predictions. A monitor over its validation split:
``rmjax.evaluation.offline.calibrate_monitor``; a stage-2 run, written to its
``operating_point.json``: ``rmjax.runs.calibrate_run`` (``python -m launch.calibrate``).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from rmjax import metrics
from rmjax.evaluation import motion
from rmjax.evaluation import progress as progress_lib

DEFAULT_TARGET_FALSE_ALARMS = 0.1
# Every (k, n) with 1 <= k <= n <= 4: 10 candidates; a k-of-n alarm lags a jump by k - 1 steps.
DEFAULT_GRID = tuple((k, n) for n in range(1, 5) for k in range(1, n + 1))
# regress_steps candidates of the phase-progress alarm (with phase_ranks), besides none.
DEFAULT_REGRESS_GRID = (2, 3, 4, 6, 8)
# (tolerance, still_steps) candidates of the stillness alarm (episodes with frame changes), besides none.
DEFAULT_STILL_GRID = tuple((tolerance, steps) for tolerance in (0.5, 1.0) for steps in (3, 4, 6, 8))
# min_command candidates of the stillness alarm's motion gate (|the arm's command|, each dim in
# [-1, 1]; motion.gate, choose_motion_gate); 0: only the frames behind no command at all.
DEFAULT_COMMAND_GRID = (0.0, 0.1, 0.2, 0.3, 0.5)
RULE_TEXT = ("alarm at step t when at least k of the last n steps have p_fail >= threshold; before step n - 1 "
             "the window is the steps seen so far")
PROGRESS_KEYS = ("regress_steps", "hold_steps", "phase_ranks")
STILLNESS_KEYS = ("still_steps", "tolerance")
DETECTION_KEYS = ("failure_detection_recall", "failure_detection_delay", "false_alarms_per_nominal_episode",
                  "false_alarm_episode_rate")


@dataclasses.dataclass(frozen=True)
class AlarmRule:
    """Alarm at t when at least ``k`` of the last ``n`` steps have p_fail >= ``threshold``."""

    threshold: float
    k: int = 1
    n: int = 1

    def __post_init__(self):
        if isinstance(self.k, bool) or isinstance(self.n, bool) or int(self.k) != self.k or int(self.n) != self.n:
            raise ValueError(f"AlarmRule: k and n must be integers, got k={self.k!r}, n={self.n!r}")
        if not 1 <= self.k <= self.n:
            raise ValueError(f"AlarmRule: need 1 <= k <= n, got k={self.k}, n={self.n}")
        if not (isinstance(self.threshold, (int, float, np.floating)) and math.isfinite(self.threshold)
                and self.threshold >= 0.0):
            raise ValueError(f"AlarmRule: threshold must be a finite p_fail >= 0, got {self.threshold!r}")
        object.__setattr__(self, "threshold", float(self.threshold))
        object.__setattr__(self, "k", int(self.k))
        object.__setattr__(self, "n", int(self.n))


def as_rule(point: AlarmRule | Mapping[str, Any], where: str = "operating point") -> AlarmRule:
    """An ``AlarmRule`` from itself or an operating-point dict (``threshold``, ``k``, ``n``)."""
    if isinstance(point, AlarmRule):
        return point
    if not isinstance(point, Mapping):
        raise ValueError(f"{where}: expected a dict with threshold, k, n, got {type(point).__name__}")
    missing = [key for key in ("threshold", "k", "n") if key not in point]
    if missing:
        raise ValueError(f"{where}: lacks {missing} (it has {sorted(point)})")
    try:
        return AlarmRule(point["threshold"], point["k"], point["n"])
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None


def check_operating_point(point: Mapping[str, Any], where: str = "operating point") -> AlarmRule:
    """``as_rule(point)``, and its completion rule (``completion``: threshold, steps), phase-progress
    and stillness alarms where it has them; a ValueError naming ``where`` and the field otherwise."""
    rule = as_rule(point, where)
    if point.get("completion") is not None:
        completion_rule(point["completion"], f"{where}: completion")
    progress_rule(point, where)
    stillness_rule(point, where)
    return rule


def progress_rule(point: Mapping[str, Any], where: str = "operating point") -> dict[str, Any] | None:
    """The point's phase-progress alarm (``progress``: regress_steps, hold_steps, phase_ranks), or
    None without one; a ValueError naming ``where`` and the field when it is malformed."""
    section = point.get("progress") if isinstance(point, Mapping) else None
    if section is None:
        return None
    if not isinstance(section, Mapping) or any(key not in section for key in PROGRESS_KEYS):
        raise ValueError(f"{where}: progress must hold {list(PROGRESS_KEYS)}, got {section!r}")
    for key in ("regress_steps", "hold_steps"):
        value = section[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{where}: progress.{key} must be an integer >= 1, got {value!r}")
    progress_lib.check_ranks(section["phase_ranks"], f"{where}: progress.phase_ranks")
    return dict(section)


def stillness_rule(point: Mapping[str, Any], where: str = "operating point") -> dict[str, Any] | None:
    """The point's stillness alarm (``stillness``: still_steps, tolerance and, where one was chosen,
    min_command: its motion gate, ``motion.gate``, applied by the orchestrator to its own commands,
    ``rmjax.orchestrator.graph``), or None without one; a ValueError naming ``where`` and the
    field when it is malformed."""
    section = point.get("stillness") if isinstance(point, Mapping) else None
    if section is None:
        return None
    if not isinstance(section, Mapping) or any(key not in section for key in STILLNESS_KEYS):
        raise ValueError(f"{where}: stillness must hold {list(STILLNESS_KEYS)}, got {section!r}")
    steps = section["still_steps"]
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"{where}: stillness.still_steps must be an integer >= 1, got {steps!r}")
    rule = {"still_steps": steps}
    for key in ("tolerance", "min_command"):
        value = section.get(key, 0.0)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{where}: stillness.{key} must be a finite number >= 0, got {value!r}")
        if key in section:
            rule[key] = float(value)
    return rule


def motion_gate(point: Mapping[str, Any]) -> float:
    """The motion gate of the point's stillness alarm (``stillness.min_command``; 0.0 without a
    stillness alarm or a gate)."""
    return float((stillness_rule(point) or {}).get("min_command", 0.0))


def completion_rule(completion: Mapping[str, Any], where: str = "completion rule") -> AlarmRule:
    """The completion rule (``threshold``, ``steps``) as the k = n = steps ``AlarmRule`` over
    p_comp; a ValueError naming ``where`` when it is malformed."""
    if not isinstance(completion, Mapping) or any(key not in completion for key in ("threshold", "steps")):
        raise ValueError(f"{where} must hold threshold and steps, got {completion!r}")
    try:
        return AlarmRule(completion["threshold"], completion["steps"], completion["steps"])
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None


def _p_fail(p_fail) -> np.ndarray:
    values = np.asarray(p_fail, np.float64)
    if values.ndim != 1:
        raise ValueError(f"p_fail must be 1-D [T], got shape {values.shape}")
    if not np.all(np.isfinite(values)):
        raise ValueError("p_fail must be finite")
    return values


def debounced_scores(p_fail, k: int, n: int) -> np.ndarray:
    """score [T] float64: the k-th largest p_fail of steps max(0, t-n+1)..t, -inf where fewer than k.

    ``score[t] >= threshold`` iff at least k of those steps have p_fail >= threshold.
    p_fail: [T].
    """
    AlarmRule(0.0, k, n)  # checks k and n
    values = _p_fail(p_fail)
    padded = np.concatenate([np.full(n - 1, -np.inf), values])
    windows = np.lib.stride_tricks.sliding_window_view(padded, n)  # [T, n], row t = steps t-n+1..t
    return np.sort(windows, axis=1)[:, n - k]


def alarm_sequence(p_fail, point: AlarmRule | Mapping[str, Any]) -> np.ndarray:
    """bool [T]: the alarm at every step of an episode under ``point`` (module docstring). p_fail: [T]."""
    rule = as_rule(point)
    return debounced_scores(p_fail, rule.k, rule.n) >= rule.threshold


def _task_ranks(section: Mapping[str, Any] | None, instruction: str | None) -> Mapping[str, float] | None:
    """The phase ranks of ``instruction`` under a progress section; None (logged) for an
    instruction the point was not calibrated on: only the p_fail rule applies then."""
    if section is None:
        return None
    if not instruction:
        raise ValueError("the operating point has a phase-progress alarm: it needs the episode's instruction")
    ranks = section["phase_ranks"].get(instruction)
    if ranks is None:
        _warn_no_phase_order(instruction, tuple(sorted(section["phase_ranks"])))
    return ranks


@functools.lru_cache(maxsize=256)
def _warn_no_phase_order(instruction: str, calibrated_on: tuple[str, ...]) -> None:
    """The warning of ``_task_ranks``, once per (instruction, point) rather than at every reset."""
    logging.warning("progress alarm: no phase order for the instruction %r (calibrated on %s); only the p_fail "
                    "rule applies", instruction, list(calibrated_on))


def progress_alarms(pred_phase, instruction: str | None, point: AlarmRule | Mapping[str, Any]) -> np.ndarray | None:
    """bool [T]: the point's phase-progress alarm over ``pred_phase`` [T] (indices into PHASES), or
    None where the point has none (or none for ``instruction``)."""
    section = progress_rule(point) if isinstance(point, Mapping) else None
    ranks = _task_ranks(section, instruction)
    if ranks is None:
        return None
    return progress_lib.regression_runs(pred_phase, ranks, section["hold_steps"]) >= section["regress_steps"]


def stillness_alarms(frame_change, point: AlarmRule | Mapping[str, Any], arm_command=None) -> np.ndarray | None:
    """bool [T]: the point's stillness alarm over ``frame_change`` [T], or None where the point has
    none; a ValueError when it has one and ``frame_change`` is None. With ``arm_command`` [T] the
    point's motion gate (``stillness.min_command``, 0: frames behind no command at all) applies
    first (``motion.gate``); frame changes without it are taken as gated already (the
    orchestrator's trial records)."""
    section = stillness_rule(point) if isinstance(point, Mapping) else None
    if section is None:
        return None
    if frame_change is None:
        raise ValueError("the operating point has a stillness alarm: it needs the episode's frame changes")
    if arm_command is not None:
        frame_change = motion.gate(frame_change, arm_command, section.get("min_command", 0.0))
    return motion.still_runs(frame_change, section["tolerance"]) >= section["still_steps"]


def rule_alarms(episode: metrics.EpisodePredictions, point: AlarmRule | Mapping[str, Any]) -> np.ndarray | None:
    """bool [T]: the point's alarms besides its p_fail rule (phase progress, stillness) OR'ed, or
    None where it has neither."""
    parts = [part for part in (progress_alarms(episode.pred_phase, episode.instruction, point),
                               stillness_alarms(episode.frame_change, point, episode.arm_command)) if part is not None]
    return np.logical_or.reduce(parts) if parts else None


def forced_alarms(episodes: Sequence[metrics.EpisodePredictions],
                  point: AlarmRule | Mapping[str, Any]) -> list[np.ndarray] | None:
    """``rule_alarms`` of every episode (all False where one has none), or None when the point
    has no part besides its p_fail rule: the ``forced`` argument of ``detection_curve``."""
    alarms = [rule_alarms(e, point) for e in episodes]
    if all(a is None for a in alarms):
        return None
    return [np.zeros(len(e.p_fail), bool) if a is None else a for a, e in zip(alarms, episodes)]


def episode_alarms(episode: metrics.EpisodePredictions, point: AlarmRule | Mapping[str, Any]) -> np.ndarray:
    """bool [T]: the alarm of ``episode`` under ``point``: its p_fail rule (``alarm_sequence``),
    OR'ed with its phase-progress and stillness alarms where it has them (``rule_alarms``)."""
    alarms = alarm_sequence(episode.p_fail, point)
    others = rule_alarms(episode, point)
    return alarms if others is None else alarms | others


class AlarmState:
    """``episode_alarms`` one step at a time: ``update(p_fail_t, phase_t, frame_change_t,
    arm_command_t) -> bool`` (the alarm at t; ``arm_command_t``, the command behind the frame,
    applies the point's motion gate where given).

    ``reset(instruction)`` starts a new episode (the instruction picks the task's phase order of
    a point with a progress alarm; ``phase`` is then required at every update). A point with a
    stillness alarm counts the steps whose ``frame_change`` (``rmjax.evaluation.motion``) is
    within its tolerance; None is a frame without a previous one (the count restarts).
    ``rebase()`` forgets the phase reached (an orchestrator resuming a task after a recovery).
    After updates with p_0..p_t, phases 0..t and frame changes 0..t the answer equals
    ``episode_alarms(...)[t]``; ``parts`` names the parts raising it at t ("p_fail",
    "progress", "stillness"; empty: no alarm).
    """

    def __init__(self, point: AlarmRule | Mapping[str, Any], instruction: str | None = None):
        self.rule = as_rule(point)
        self._progress_section = progress_rule(point) if isinstance(point, Mapping) else None
        self._stillness = stillness_rule(point) if isinstance(point, Mapping) else None
        self._above: collections.deque[bool] = collections.deque(maxlen=self.rule.n)
        self._progress: progress_lib.ProgressState | None = None
        self.reset(instruction)

    def reset(self, instruction: str | None = None) -> None:
        self._above.clear()
        self.parts: tuple[str, ...] = ()
        self._progress, self._instruction = None, instruction
        self._still = None if self._stillness is None else motion.StillCount(self._stillness["tolerance"])
        if self._progress_section is not None and instruction is not None:
            ranks = _task_ranks(self._progress_section, instruction)
            if ranks is not None:
                self._progress = progress_lib.ProgressState(ranks, self._progress_section["hold_steps"])

    def rebase(self) -> None:
        if self._progress is not None:
            self._progress.rebase()

    def update(self, p_fail: float, phase: str | None = None, frame_change: float | None = None,
               arm_command: float | None = None) -> bool:
        value = float(p_fail)
        if not math.isfinite(value):
            raise ValueError(f"AlarmState.update: p_fail must be finite, got {p_fail!r}")
        if self._progress_section is not None and self._instruction is None:
            raise ValueError("AlarmState.update: this point has a phase-progress alarm; call reset(instruction) first")
        self._above.append(value >= self.rule.threshold)
        parts = ["p_fail"] if sum(self._above) >= self.rule.k else []
        if self._progress is not None:
            if phase is None:
                raise ValueError("AlarmState.update: this point's phase-progress alarm needs the predicted phase")
            if self._progress.update(phase) >= self._progress_section["regress_steps"]:
                parts.append("progress")
        if (self._still is not None and arm_command is not None
                and motion.idle(arm_command, self._stillness.get("min_command", 0.0))):
            frame_change = None   # the motion gate: the arm was not asked to move (motion.gate)
        if self._still is not None and self._still.update(frame_change) >= self._stillness["still_steps"]:
            parts.append("stillness")
        self.parts = tuple(parts)
        return bool(parts)


# ----------------------------------------------------------------------------- calibration


def conformal_index(num_nominal: int, alpha: float) -> int:
    """j = ceil((m + 1)(1 - alpha)), at least 1: the order statistic of the split-conformal
    (1 - alpha) quantile of m calibration scores; j > m means m is too small for alpha."""
    if num_nominal < 1:
        raise ValueError("conformal_index: no nominal episode to calibrate on")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"conformal_index: alpha must be in (0, 1), got {alpha}")
    # The small slack keeps e.g. (9 + 1) * (1 - 0.1) == 9.000000000000002 at 9.
    return max(1, math.ceil((num_nominal + 1) * (1.0 - alpha) - 1e-9))


def _above(value: float) -> float:
    """The smallest threshold (>= 0) that ``value`` does not reach: alarms need score >= threshold."""
    return max(float(np.nextafter(value, np.inf)), 0.0)


def conformal_threshold(nominal_max_scores, alpha: float) -> tuple[float, float]:
    """``(threshold, bound)``: the split-conformal threshold of m nominal calibration scores [m]
    (each episode's largest debounced score) and its bound on P(score of a new exchangeable
    episode >= threshold). Too few scores for alpha (j > m): just above the largest, bound 1/(m+1)."""
    ordered = np.sort(np.asarray(nominal_max_scores, np.float64).ravel())
    m = ordered.size
    j = min(conformal_index(m, alpha), m)
    return _above(ordered[j - 1]), (m + 1 - j) / (m + 1)


def _detection(episodes, scores, threshold: float) -> dict[str, float]:
    return metrics.failure_detection(episodes, [s >= threshold for s in scores], warn=False)


def _scores(episodes: Sequence[metrics.EpisodePredictions], k: int, n: int, forced=None) -> list[np.ndarray]:
    """The debounced scores of every episode, +inf where ``forced`` (one bool [T] per episode:
    another alarm OR'ed with this rule, the progress alarm) fires."""
    scores = [debounced_scores(e.p_fail, k, n) for e in episodes]
    if forced is None:
        return scores
    return [np.where(np.asarray(f, bool), np.inf, s) for s, f in zip(scores, forced, strict=True)]


def threshold_for_budget(episodes: Sequence[metrics.EpisodePredictions], k: int, n: int,
                         target_false_alarms_per_episode: float = DEFAULT_TARGET_FALSE_ALARMS,
                         forced: Sequence[np.ndarray] | None = None, where: str = "the validation split"
                         ) -> dict[str, Any]:
    """The lowest threshold of the (k, n) rule within the budget (module docstring), OR'ed with
    the ``forced`` alarms (one bool [T] per episode) where given.

    Returns ``threshold``, ``conformal_bound``, ``meets_target`` (the bound <= the target),
    ``feasible`` (the budget is met on ``episodes``: always without ``forced``; with it, False
    when the forced alarms alone exceed it or fire in too many nominal episodes for a finite
    conformal threshold) and the validation metrics of ``metrics.failure_detection`` there.
    """
    scores = _scores(episodes, k, n, forced)
    nominal_max = np.sort([s.max() for s, e in zip(scores, episodes) if e.is_nominal])
    if nominal_max.size == 0:
        raise ValueError(f"calibration: {where} holds no nominal episode; the false-alarm budget cannot be "
                         "calibrated")
    conformal, bound = conformal_threshold(nominal_max, target_false_alarms_per_episode)
    higher = [_above(value) for value in nominal_max if _above(value) > conformal and np.isfinite(value)]
    never = _above(1.0)  # no p_fail reaches it: only the forced alarms remain
    for threshold in [min(conformal, never), *(min(value, never) for value in higher), never]:
        detection = _detection(episodes, scores, threshold)
        if detection["false_alarms_per_nominal_episode"] <= target_false_alarms_per_episode:
            break
    feasible = (np.isfinite(conformal)
                and detection["false_alarms_per_nominal_episode"] <= target_false_alarms_per_episode)
    return {"threshold": threshold, "conformal_bound": bound, "meets_target": bound <= target_false_alarms_per_episode,
            "feasible": bool(feasible), **detection}


def _finite_or_none(value):
    return None if isinstance(value, float) and math.isnan(value) else value


def detection_of(episodes: Sequence[metrics.EpisodePredictions], alarms: Sequence[np.ndarray]) -> dict[str, Any]:
    """The ``DETECTION_KEYS`` of ``alarms`` (one bool [T] per episode, e.g. ``episode_alarms``
    under each episode's own point) on ``episodes``, as a point's ``validation`` holds them
    (None for an undefined one, e.g. no delay without a detection)."""
    measured = metrics.failure_detection(episodes, alarms, warn=False)
    return {key: _finite_or_none(measured[key]) for key in DETECTION_KEYS}


def candidate_ranking(candidate: Mapping[str, Any]) -> tuple:
    """Sort key of the candidates, best first: feasible, then the highest recall, the smallest
    delay, the fewest false alarms, no progress alarm (else the largest regress_steps), no
    stillness alarm (else the largest still_steps, the smallest tolerance), n, k."""
    recall = candidate["failure_detection_recall"]
    delay = candidate["failure_detection_delay"]
    regress, still = candidate.get("regress_steps"), candidate.get("still_steps")
    return (not candidate["feasible"], -(0.0 if math.isnan(recall) else recall),
            math.inf if math.isnan(delay) else delay, candidate["false_alarms_per_nominal_episode"],
            regress is not None, -(regress or 0), still is not None, -(still or 0),
            candidate.get("still_tolerance") or 0.0, candidate["n"], candidate["k"])


def _rule_options(episodes: Sequence[metrics.EpisodePredictions], phase_ranks, regress_grid, hold_steps,
                  still_grid) -> list[dict[str, Any]]:
    """Every combination of the progress options (none, each regress_steps) and the stillness
    options (none, each (tolerance, still_steps)): ``{regress_steps, still_tolerance,
    still_steps, forced}`` with ``forced`` one bool [T] per episode (None: neither)."""
    progress_options: list[tuple[int | None, list | None]] = [(None, None)]
    if phase_ranks is not None:
        progress_lib.check_ranks(phase_ranks, "calibrate: phase_ranks")
        missing = sorted({e.instruction for e in episodes} - set(phase_ranks))
        if missing:
            raise ValueError(f"calibrate: phase_ranks lack the instructions {missing[:3]} of the episodes")
        runs = [progress_lib.regression_runs(e.pred_phase, phase_ranks[e.instruction], hold_steps) for e in episodes]
        progress_options += [(int(m), [run >= m for run in runs]) for m in regress_grid]
    still_options: list[tuple[float | None, int | None, list | None]] = [(None, None, None)]
    if still_grid and all(e.frame_change is not None for e in episodes):
        runs_at = {float(tolerance): [motion.still_runs(e.frame_change, tolerance) for e in episodes]
                   for tolerance in dict.fromkeys(tolerance for tolerance, _ in still_grid)}
        for tolerance, steps in still_grid:
            still_options.append((float(tolerance), int(steps), [run >= steps for run in runs_at[float(tolerance)]]))
    elif still_grid:
        logging.info("calibration: the episodes carry no frame changes; no stillness alarm")
    options = []
    for regress, progress in progress_options:
        for tolerance, steps, still in still_options:
            parts = [part for part in (progress, still) if part is not None]
            forced = [np.logical_or.reduce(pair) for pair in zip(*parts)] if parts else None
            options.append({"regress_steps": regress, "still_tolerance": tolerance, "still_steps": steps,
                            "forced": forced})
    return options


def _option_sections(candidate: Mapping[str, Any], phase_ranks, hold_steps: int) -> dict[str, Any]:
    """The ``progress`` / ``stillness`` sections of an operating point for a candidate's options."""
    sections = {}
    if candidate["regress_steps"] is not None:
        sections["progress"] = {"regress_steps": candidate["regress_steps"], "hold_steps": int(hold_steps),
                                "phase_ranks": {key: dict(value) for key, value in phase_ranks.items()}}
    if candidate["still_steps"] is not None:
        sections["stillness"] = {"still_steps": candidate["still_steps"], "tolerance": candidate["still_tolerance"]}
    return sections


def _held_out_candidate(episodes: Sequence[metrics.EpisodePredictions], held_out: Sequence[metrics.EpisodePredictions],
                        k: int, n: int, target: float, forced, held_out_forced) -> dict[str, Any]:
    """``threshold_for_budget``'s fields for one candidate whose threshold is set on the held-out
    nominal episodes (``held_out_forced``: its other alarms there), with the validation metrics
    at that threshold (``forced``: its other alarms on ``episodes``) and ``held_out``'s
    DETECTION_KEYS."""
    measured = threshold_for_budget(held_out, k, n, target, held_out_forced, where="the held-out calibration split")
    detection = _detection(episodes, _scores(episodes, k, n, forced), measured["threshold"])
    feasible = measured["feasible"] and detection["false_alarms_per_nominal_episode"] <= target
    return {**detection, "threshold": measured["threshold"], "conformal_bound": measured["conformal_bound"],
            "meets_target": measured["meets_target"], "feasible": bool(feasible),
            "num_nominal_episodes": measured["num_nominal_episodes"],
            "held_out": {key: _finite_or_none(measured[key]) for key in DETECTION_KEYS}}


def calibrate(episodes: Iterable[metrics.EpisodePredictions | Mapping[str, Any]], *,
              target_false_alarms_per_episode: float = DEFAULT_TARGET_FALSE_ALARMS,
              grid: Sequence[tuple[int, int]] = DEFAULT_GRID, chosen_on: str = "validation",
              phase_ranks: Mapping[str, Mapping[str, float]] | None = None,
              regress_grid: Sequence[int] = DEFAULT_REGRESS_GRID,
              hold_steps: int = progress_lib.HOLD_STEPS,
              still_grid: Sequence[tuple[float, int]] = DEFAULT_STILL_GRID,
              conformal_episodes: Iterable[metrics.EpisodePredictions | Mapping[str, Any]] | None = None,
              threshold_on: str = "calibration") -> dict[str, Any]:
    """The operating point chosen on the validation split's per-episode predictions (the
    thresholds set on held-out nominal episodes where ``conformal_episodes`` are given).

    Args:
      episodes: the validation episodes (``EpisodePredictions``: p_fail [T], labels, is_nominal;
        with ``phase_ranks`` also pred_phase and instruction).
      target_false_alarms_per_episode: the budget (alpha of the conformal bound).
      grid: the (k, n) candidates.
      chosen_on: what ``episodes`` are, recorded in the point (the validation split; for a
        closed loop, e.g. shadow trials of the orchestrator: ``rmjax.orchestrator.scoring``).
      phase_ranks: instruction -> phase order (``progress.phase_ranks``): every (k, n) is also
        tried with the phase-progress alarm at each ``regress_grid`` value (module docstring).
      hold_steps: the progress alarm's steps for a phase to count as reached.
      still_grid: (tolerance, still_steps) of the stillness alarm, each tried with every other
        option where every episode carries ``frame_change`` (empty: no stillness alarm).
      conformal_episodes: held-out episodes whose nominal ones set every candidate's threshold
        (module docstring; with ``pred_phase``, ``instruction`` and ``frame_change`` as
        ``episodes``); None: the validation split sets them.
      threshold_on: what ``conformal_episodes`` are, recorded in the point.

    Returns the ``operating_point.json`` dict: threshold, k, n, target_false_alarms_per_episode,
    conformal_bound, conformal_bound_over_grid, meets_target, chosen_on, threshold_on (``chosen_on``
    without held-out episodes), rule, num_nominal_episodes (those the thresholds were set on),
    num_failure_episodes (the validation's), validation (the chosen point's DETECTION_KEYS
    there), held_out (the same on the held-out episodes, where given), candidates (every (k, n)
    [and regress_steps, still_tolerance, still_steps] with its threshold and validation metrics)
    and, where the chosen one has them, progress (regress_steps, hold_steps, phase_ranks) and
    stillness (still_steps, tolerance). NaN metrics are None (JSON null).
    """
    episodes = [metrics.as_episode(e) for e in episodes]
    if not episodes:
        raise ValueError("calibrate: no validation episodes")
    grid = [tuple(int(v) for v in pair) for pair in grid]
    if not grid:
        raise ValueError("calibrate: empty (k, n) grid")
    options = _rule_options(episodes, phase_ranks, regress_grid, hold_steps, still_grid)
    held_out = None if conformal_episodes is None else [metrics.as_episode(e) for e in conformal_episodes]
    target = target_false_alarms_per_episode
    candidates = []
    for option in options:
        parts = {key: value for key, value in option.items() if key != "forced"}
        if held_out is None:
            candidates += [{"k": k, "n": n, **parts, **threshold_for_budget(episodes, k, n, target, option["forced"])}
                           for k, n in grid]
            continue
        shape = {"threshold": 0.0, "k": 1, "n": 1, **_option_sections(parts, phase_ranks, hold_steps)}
        held_out_forced = forced_alarms(held_out, shape)
        candidates += [{"k": k, "n": n, **parts,
                        **_held_out_candidate(episodes, held_out, k, n, target, option["forced"], held_out_forced)}
                       for k, n in grid]
    best = min(candidates, key=candidate_ranking)
    if not best["num_failure_episodes"]:
        logging.warning("calibration: the validation split holds no failure episode; (k, n) is chosen by false "
                        "alarms alone")
    threshold_on = chosen_on if held_out is None else threshold_on
    if not best["meets_target"]:
        logging.warning("calibration: %d nominal episodes of the %s cannot bound P(false alarm) by %g; the bound "
                        "is %.3f (no false alarm there)", best["num_nominal_episodes"], threshold_on, target,
                        best["conformal_bound"])
    option_keys = [key for key in ("regress_steps", "still_tolerance", "still_steps")
                   if any(option[key] is not None for option in options)]
    point = {
        "threshold": best["threshold"], "k": best["k"], "n": best["n"],
        "target_false_alarms_per_episode": float(target),
        "conformal_bound": best["conformal_bound"],
        "conformal_bound_over_grid": min(1.0, len(candidates) * best["conformal_bound"]),
        "meets_target": bool(best["meets_target"]), "chosen_on": chosen_on, "threshold_on": threshold_on,
        "rule": RULE_TEXT, "num_nominal_episodes": best["num_nominal_episodes"],
        "num_failure_episodes": best["num_failure_episodes"],
        "validation": {key: _finite_or_none(best[key]) for key in DETECTION_KEYS},
        **({"held_out": best["held_out"]} if held_out is not None else {}),
        "candidates": [{"k": c["k"], "n": c["n"], **{key: c[key] for key in option_keys},
                        **({"feasible": c["feasible"]} if option_keys else {}),
                        "threshold": c["threshold"], **{key: _finite_or_none(c[key]) for key in DETECTION_KEYS}}
                       for c in candidates],
    }
    point.update(_option_sections(best, phase_ranks, hold_steps))
    logging.info("operating point: %s; validation recall %s%%, delay %s, %s false alarms per nominal episode; "
                 "conformal bound %.3f", describe_alarm(point),
                 point["validation"]["failure_detection_recall"], point["validation"]["failure_detection_delay"],
                 point["validation"]["false_alarms_per_nominal_episode"], point["conformal_bound"])
    return point


def gate_ranking(point: Mapping[str, Any]) -> tuple:
    """Sort key of the points of the motion gates, best first: within the budget, then the highest
    recall, the smallest delay, the fewest false alarms (ties: the first, smallest gate)."""
    scores = point["validation"]
    recall, delay = scores["failure_detection_recall"], scores["failure_detection_delay"]
    false_alarms = scores["false_alarms_per_nominal_episode"]
    return (false_alarms > point["target_false_alarms_per_episode"], -(recall or 0.0),
            math.inf if delay is None else delay, false_alarms)


def choose_motion_gate(choose, gates: Iterable[float]) -> dict[str, Any]:
    """The best of ``choose(min_command)`` (an operating point chosen with the frame changes under
    that motion gate) over ``gates`` (``gate_ranking``; ties: the smallest gate); its
    ``stillness.min_command`` is the gate where it has a stillness alarm, ``motion_gates`` lists
    every gate's choice."""
    chosen = {gate: choose(gate) for gate in sorted({float(gate) for gate in gates})}
    if not chosen:
        raise ValueError("choose_motion_gate: no gate to try")
    gate, point = min(chosen.items(), key=lambda item: gate_ranking(item[1]))
    if "stillness" in point:
        point["stillness"]["min_command"] = gate
    point["motion_gates"] = [{"min_command": value, "stillness": option.get("stillness"), **option["validation"]}
                             for value, option in chosen.items()]
    return point


def check_gate_inputs(episodes: Sequence[metrics.EpisodePredictions], point: Mapping[str, Any], where: str) -> None:
    """A ValueError naming ``where`` when ``point``'s stillness alarm has a motion gate and an
    episode does not carry the arm's commands it needs (predictions written before them)."""
    gate = motion_gate(point) if isinstance(point, Mapping) else 0.0
    missing = [e.episode_id for e in episodes if e.arm_command is None]
    if gate > 0 and missing:
        raise ValueError(f"{where}: the operating point's stillness alarm has a motion gate (min_command {gate}), "
                         f"but the episodes {missing[:3]} carry no arm_command (predictions written before it)")


def gated_episodes(episodes: Sequence[metrics.EpisodePredictions], min_command: float) -> list[metrics.EpisodePredictions]:
    """The episodes with their frame changes under the motion gate ``min_command`` (``motion.gate``
    over each one's ``arm_command``; at 0 those without one stay as they are, above 0 they are a
    ValueError naming them)."""
    missing = [e.episode_id for e in episodes if e.arm_command is None or e.frame_change is None]
    if missing and min_command > 0:
        raise ValueError(f"motion gate {min_command}: the episodes {missing[:3]} carry no arm_command / frame_change")
    return [e if e.arm_command is None or e.frame_change is None else
            dataclasses.replace(e, frame_change=motion.gate(e.frame_change, e.arm_command, min_command))
            for e in episodes]


def episodes_cut_at_events(scores, events: Sequence[tuple[int, int]], episode_id: str = "", *,
                           early_tolerance: int = 0, pred_phase=None, frame_change=None,
                           instruction: str = "") -> list[metrics.EpisodePredictions]:
    """One run's per-step score [T] (p_fail, or p_comp for the completion rule) cut into
    calibration episodes at its events ``[(start, end)]`` (ascending, disjoint).

    Before each event, the steps since the previous event ended and up to the event's window
    (``start - early_tolerance``) are a nominal episode: a rule firing there fires falsely. Each
    event is a failure episode from the previous event's end (so a k-of-n rule sees the steps
    before the window) to the event's end, labelled from the window's start: firing after the
    event ended does not catch it. The steps after the last event are a nominal episode. Empty
    pieces are left out. Ids: ``episode_id`` + ``/nominal<i>`` or ``/event<i>``. ``pred_phase``
    (int [T], indices into PHASES) and ``frame_change`` ([T]) are cut alike where given, and every
    piece carries ``instruction`` (the other alarm parts can then be calibrated on the pieces).
    """
    scores = _p_fail(scores)
    steps = len(scores)
    phase = np.zeros(steps, np.int64) if pred_phase is None else np.asarray(pred_phase, np.int64)
    change = None if frame_change is None else motion.check_change(frame_change, f"{episode_id}: frame_change")
    if phase.shape != (steps,) or (change is not None and change.shape != (steps,)):
        raise ValueError(f"{episode_id or 'episode'}: pred_phase {phase.shape} / frame_change "
                         f"{None if change is None else change.shape} must be [T={steps}] as the scores")

    def piece(begin: int, end: int, onset: int | None, name: str) -> metrics.EpisodePredictions:
        true_fail = np.zeros(end - begin, np.int64)
        if onset is not None:
            true_fail[onset:] = 1
        zeros = np.zeros(end - begin, np.int64)
        return metrics.EpisodePredictions(zeros, phase[begin:end], scores[begin:end], true_fail, np.zeros(end - begin),
                                          zeros, np.ones(end - begin, bool), onset is None, f"{episode_id}/{name}",
                                          instruction, None if change is None else change[begin:end])

    pieces, begin = [], 0
    for index, (start, end) in enumerate(events):
        if not begin <= start < end <= steps:
            raise ValueError(f"{episode_id or 'episode'}: event [{start}, {end}) is outside its {steps} steps "
                             f"or before the previous event's end {begin}")
        window = max(begin, start - early_tolerance)
        if window > begin:
            pieces.append(piece(begin, window, None, f"nominal{index}"))
        pieces.append(piece(begin, end, window - begin, f"event{index}"))
        begin = end
    if begin < steps:
        pieces.append(piece(begin, steps, None, f"nominal{len(events)}"))
    return pieces


# The completion rule: the orchestrator declares the task done once p_comp >= threshold for
# ``steps`` steps in a row, i.e. the k-of-n rule with k = n = steps over p_comp. Calibrated as
# the alarm is: declaring done before the first completed step is the false alarm (it ends a
# trial that is not finished), declaring it after is the detection.
DEFAULT_TARGET_PREMATURE = 0.05
COMPLETION_RULE_TEXT = ("done at step t when p_comp >= threshold at each of the last `steps` steps; chosen on the "
                        "episodes of `chosen_on` so that P(done before the task is complete) <= the target")


def completion_episodes(episodes: Iterable[metrics.EpisodePredictions | Mapping[str, Any]]
                        ) -> list[metrics.EpisodePredictions]:
    """Validation episodes -> the completion rule's calibration episodes: p_comp before the
    first completed (labelled) step is a nominal piece, the episode from there its event."""
    pieces = []
    for episode in (metrics.as_episode(e) for e in episodes):
        onset = metrics.failure_onset(episode.true_comp, episode.label_mask)
        events = [] if onset is None else [(onset, len(episode.p_comp))]
        pieces += episodes_cut_at_events(episode.p_comp, events, episode.episode_id)
    return pieces


def calibrate_completion(episodes: Iterable[metrics.EpisodePredictions | Mapping[str, Any]], *,
                         target_premature_per_episode: float = DEFAULT_TARGET_PREMATURE,
                         max_steps: int = 4, chosen_on: str = "validation") -> dict[str, Any]:
    """The completion rule (threshold, steps) chosen on the validation episodes: for every
    ``steps`` in 1..max_steps the split-conformal p_comp threshold for the premature budget,
    then the one that declares the most completed episodes done, soonest (``calibrate``).

    Its "nominal" pieces are every episode before it completes, failures included (which never
    complete, and whose p_comp creeps up as the task is half done): a held-out split of nominal
    runs is no sample of those, so, unlike the alarm's, this threshold is always the validation
    split's (set on the calibration corpus, the test split's premature "done" rose 0.045 -> 0.182
    per episode for ``robomonitor_b25_s1``, 2026-12-24).

    ``chosen_on`` names the episodes (e.g. the loop's shadow trials, ``table2.shadow_completion_rule``).

    Returns threshold, steps, target_premature_per_episode, conformal_bound, meets_target,
    chosen_on, rule and validation: completion_recall (% of completed episodes declared done
    after completing), completion_delay (steps), premature_per_episode, premature_episode_rate
    (% of episodes declared done before they were)."""
    if max_steps < 1:
        raise ValueError(f"calibrate_completion: max_steps must be >= 1, got {max_steps}")
    point = calibrate(completion_episodes(episodes), target_false_alarms_per_episode=target_premature_per_episode,
                      grid=[(steps, steps) for steps in range(1, max_steps + 1)], chosen_on=chosen_on)
    return {"threshold": point["threshold"], "steps": point["k"],
            "target_premature_per_episode": float(target_premature_per_episode),
            "conformal_bound": point["conformal_bound"], "meets_target": point["meets_target"],
            "chosen_on": point["chosen_on"], "rule": COMPLETION_RULE_TEXT,
            "validation": _as_completion_metrics(point["validation"])}


# The completion rule's metrics and the failure-detection metrics they are computed as.
COMPLETION_KEYS = {"completion_recall": "failure_detection_recall", "completion_delay": "failure_detection_delay",
                   "premature_per_episode": "false_alarms_per_nominal_episode",
                   "premature_episode_rate": "false_alarm_episode_rate"}


def _as_completion_metrics(measured: Mapping[str, Any]) -> dict[str, Any]:
    return {key: _finite_or_none(measured[source]) for key, source in COMPLETION_KEYS.items()}


def completion_metrics(episodes: Iterable[metrics.EpisodePredictions | Mapping[str, Any]],
                       completion: Mapping[str, Any]) -> dict[str, Any]:
    """``COMPLETION_KEYS`` of the completion rule ``completion`` (threshold, steps) on ``episodes``
    (e.g. the test split at the run's calibrated rule); NaN metrics are None."""
    pieces = completion_episodes(episodes)
    rule = completion_rule(completion)
    return _as_completion_metrics(metrics.failure_detection(pieces, [alarm_sequence(p.p_fail, rule) for p in pieces],
                                                            warn=False))


def describe_alarm(point: Mapping[str, Any]) -> str:
    """The alarm of an operating point in words: its k-of-n p_fail rule and the other parts it has."""
    progress, stillness = point.get("progress"), point.get("stillness")
    return (f"{point['k']} of the last {point['n']} steps with p_fail >= {point['threshold']:.4f}"
            + (f", or the predicted phase back below the one reached for {progress['regress_steps']} steps in a row"
               if progress else "")
            + (f", or the frames changing by <= {stillness['tolerance']:g} levels for {stillness['still_steps']} "
               "steps in a row" if stillness else "")
            + (f" while the arm is commanded (|command| >= {stillness['min_command']:g})"
               if stillness and stillness.get("min_command") else ""))


def summary(point: Mapping[str, Any]) -> str:
    """An operating point of ``calibrate`` in a few lines (rule, guarantee, calibration metrics, the
    held-out false alarms where its thresholds were set on held-out runs, the completion rule)."""
    chosen_on, measured = point.get("chosen_on", "validation"), point["validation"]
    threshold_on = point.get("threshold_on", chosen_on)
    held_out = ([f"{threshold_on} (held out): " + ", ".join(f"{key} {point['held_out'][key]}" for key in DETECTION_KEYS[2:])]
                if "held_out" in point else [])
    return "\n".join([
        f"alarm: {describe_alarm(point)}",
        f"P(false alarm on a new nominal episode) <= {point['conformal_bound']:.3f} (target "
        f"{point['target_false_alarms_per_episode']:g}, {point['num_nominal_episodes']} nominal episodes of the "
        f"{threshold_on}{'' if point['meets_target'] else ': too few for the target'}; over the grid "
        f"<= {point['conformal_bound_over_grid']:.3f})",
        f"{chosen_on}: " + ", ".join(f"{key} {measured[key]}" for key in DETECTION_KEYS),
    ] + held_out + ([f"done: p_comp >= {completion['threshold']:.4f} for {completion['steps']} steps in a row ("
          f"{completion['chosen_on']}: " + ", ".join(f"{key} {value}" for key, value in completion["validation"].items())
          + ")"] if (completion := point.get("completion")) else []))


def detection_curve(episodes: Sequence[metrics.EpisodePredictions], k: int, n: int, *,
                    max_points: int = 200, forced: Sequence[np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Recall vs false alarms of the (k, n) rule as its threshold sweeps the episodes' scores
    (OR'ed with the ``forced`` alarms, one bool [T] per episode, where given: ``rule_alarms``).

    Returns ``threshold``, ``failure_detection_recall`` (%), ``false_alarms_per_nominal_episode``,
    all float64 [P] with P <= max_points + 1, thresholds ascending; the last threshold is above
    every score (no p_fail alarm at all).
    """
    scores = _scores(episodes, k, n, forced)
    finite = np.unique(np.concatenate([s[np.isfinite(s)] for s in scores] + [np.zeros(0)]))
    if finite.size > max_points:
        finite = finite[np.unique(np.round(np.linspace(0, finite.size - 1, max_points)).astype(np.int64))]
    thresholds = np.r_[finite, _above(finite[-1]) if finite.size else 0.0]
    rows = [_detection(episodes, scores, threshold) for threshold in thresholds]
    return {"threshold": thresholds,
            **{key: np.array([row[key] for row in rows], np.float64)
               for key in ("failure_detection_recall", "false_alarms_per_nominal_episode")}}
