"""The stillness alarm: a stalled robot seen as camera frames that stop changing.

A jammed arm (the benchmark's ``arm_stall``) freezes the scene while the task is undone: every
camera's frame repeats. The monitor learns this poorly from a few labelled episodes (0-5 of 9
stalls detected across the study's runs), yet it needs no label and no model at all:

* ``frame_change(previous, current)``: the mean absolute difference of two multi-camera frames
  ``uint8 [C, h, w, 3]`` (the monitor's resized inputs), in intensity levels (0-255). The first
  frame of an episode has no previous one: ``FIRST_CHANGE`` (+inf, never still).
* ``still_runs(change, tolerance)``: at every step, how many steps in a row the change has been
  <= ``tolerance`` (``TOLERANCE``: a rendered frame of an unchanged scene repeats exactly; a
  camera's sensor noise needs a larger value, stored with the operating point).
* The alarm fires at t when that count is >= ``still_steps``, OR'ed with the p_fail rule and the
  phase-progress alarm; ``rmjax.evaluation.calibration.calibrate`` chooses ``still_steps`` (or
  none) together with them for the false-alarm budget, so a nominal pause (a grasp closing, the
  steps after success) longer than the candidate makes it infeasible rather than a false alarm.
  ``StillCount`` is the same count one step at a time (``AlarmState``: the streaming monitor,
  the orchestrator).
* The motion gate: still frames are evidence of a jam only where the arm was asked to move.
  ``gate(change, arm_command, min_command)`` withholds (+inf: never still, the count restarts)
  the change of every frame whose command behind it (|the previous action| over the arm's dims)
  was no command at all (0: a grasp closing) or below ``min_command`` (a controller that has
  converged; ``idle``), as the orchestrator does with its own commands
  (``rmjax.orchestrator.graph.motion_gate``).

Pure NumPy.
"""

from __future__ import annotations

import math

import numpy as np

TOLERANCE = 0.5        # intensity levels: below any motion of the arm or object at 128 px
FIRST_CHANGE = math.inf


def frame_change(previous: np.ndarray | None, current: np.ndarray) -> float:
    """Mean |current - previous| over every camera, pixel and channel (uint8 [C, h, w, 3] both);
    ``FIRST_CHANGE`` without a previous frame. ValueError on differing shapes."""
    current = np.asarray(current)
    if previous is None:
        return FIRST_CHANGE
    previous = np.asarray(previous)
    if previous.shape != current.shape:
        raise ValueError(f"frame_change: frames of shapes {previous.shape} and {current.shape}")
    return float(np.mean(np.abs(current.astype(np.int16) - previous.astype(np.int16))))


def check_change(change, where: str = "frame_change") -> np.ndarray:
    """float64 [T] of per-step changes (each >= 0, +inf allowed); ValueError naming ``where`` otherwise."""
    values = np.asarray(change, np.float64)
    if values.ndim != 1:
        raise ValueError(f"{where} must be 1-D [T], got shape {values.shape}")
    if np.any(np.isnan(values)) or np.any(values < 0):
        raise ValueError(f"{where} must hold changes >= 0 (+inf at an episode's first step), no NaN")
    return values


class StillCount:
    """``still_runs`` one step at a time: ``update(change) -> int`` (the count at t; None is a
    first frame, never still); ``reset()`` starts a new episode."""

    def __init__(self, tolerance: float = TOLERANCE):
        if isinstance(tolerance, bool) or not (math.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"StillCount: tolerance must be a finite number >= 0, got {tolerance!r}")
        self.tolerance = float(tolerance)
        self.reset()

    def reset(self) -> None:
        self._run = 0

    def update(self, change: float | None) -> int:
        value = FIRST_CHANGE if change is None else float(change)
        if math.isnan(value) or value < 0:
            raise ValueError(f"StillCount.update: a change must be >= 0 (None at a first frame), got {change!r}")
        self._run = self._run + 1 if value <= self.tolerance else 0
        return self._run


def still_runs(change, tolerance: float = TOLERANCE) -> np.ndarray:
    """int64 [T]: at every step, how many steps in a row ``change`` [T] has been <= ``tolerance``."""
    count = StillCount(tolerance)
    return np.array([count.update(value) for value in check_change(change)], np.int64)


def idle(arm_command, min_command: float):
    """Whether the arm was not asked to move: no command at all (0) or one below ``min_command``
    (elementwise over an array; +inf, the first frame's, is never idle)."""
    command = np.asarray(arm_command, np.float64)
    return (command == 0) | (command < float(min_command))


def gate(change, arm_command, min_command: float) -> np.ndarray:
    """float64 [T]: ``change`` [T] with +inf where the command behind the frame, ``arm_command``
    [T] (+inf at the first), was ``idle`` (module docstring; 0: only where there was none)."""
    values = check_change(change)
    commands = np.asarray(arm_command, np.float64)
    if commands.shape != values.shape:
        raise ValueError(f"motion.gate: arm_command {commands.shape} and change {values.shape} must both be [T]")
    return np.where(idle(commands, min_command), FIRST_CHANGE, values)
