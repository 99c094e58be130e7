"""A skill graph and the orchestrator that walks it on a monitor's predictions (pure logic).

A ``TaskGraph`` is the nominal chain of skills of one task; each ``Node`` names its skill, the
monitor phase that says the skill is under way, and the predefined recoveries to run on an
alarm while it is active. ``Orchestrator.update`` is called once per control step with the
monitor's ``Prediction`` (or None: open loop) and whether the running skill says it finished;
it decides which skill runs next:

  * edges: node i -> node j > i once the predicted phase is node j's for ``confirm_steps``
    consecutive steps; DONE once ``p_comp >= completion_threshold`` for ``completion_steps``
    steps (the run's calibrated completion rule, ``calibration.calibrate_completion``, where given;
    ``declared_complete`` then says the monitor ended the trial, which Table II checks against the
    simulator's success: ``scoring.table_row``'s false completions).
    Only the monitor's answer is read, never the simulator's state;
  * recovery: on a raised alarm (``alarm.update(p_fail, phase, frame_change)``, the run's calibrated
    rule) the node's
    recovery runs (``recovery_if_lost`` when the monitor reports a phase before the node's:
    the object was lost). When the recovery skill finishes and the monitor now reports the
    object lost, the node's ``recovery_if_lost`` follows (once; e.g. back off, then see that a
    drop happened and re-grasp); otherwise the graph resumes at the node of the phase the
    monitor then reports. The alarm re-arms once it has cleared, or ``rearm_steps`` steps after
    the resume (a monitor still alarming then says the recovery did not remove the failure;
    ``rearm_steps=None``: only once it has cleared), and never within ``rearm_hold_steps`` steps
    of the resume (a refractory period: the resumed skill re-approaching a dropped object or a
    button it missed looks like the failure it recovers from until it is under way);
    after ``max_recoveries`` recoveries a further alarm aborts the trial (the orchestrator
    gives up);
  * the motion gate of the stillness alarm: a frame that does not change is evidence of a jam only
    if the arm was asked to move. The frame change is withheld (None: the still count restarts)
    while the running skill reports itself finished (it holds the arm on purpose) and where the
    command behind the frame (the previous step's, ``commanded``: |xyz| of the skill's action)
    was none (0: a grasp closing) or below ``still_min_command`` (a controller that has converged;
    ``rmjax.evaluation.motion.idle``);
  * skill time-out (``skill_timeout_steps`` > 0): when the running skill has reported itself
    finished for that many steps in a row and the monitor has confirmed neither the next
    phase nor completion, the orchestrator falls back on the skill as open loop would: the
    next node starts (a ``timeout`` event), or after the last node the trial is DONE (the
    task's own success flag then says whether it was). Without it, a monitor that never
    reports the next phase (a reach that stopped beside the object) stalls the graph until
    the trial's step budget runs out. With ``alarm_unconfirmed_completion`` the last node's
    time-out is an alarm instead (raised by "completion": the chain is through, the monitor
    does not see the task done), handled as any alarm (recovery, retry limit);
  * open loop (``prediction is None``): the next node starts when the running skill finishes,
    DONE after the last one; no alarm, no recovery.

Every decision is logged as an ``Event`` (step, kind, detail) for the trial record and the
filmstrips.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

from rmjax.data import schema
from rmjax.evaluation import motion

RUN, RECOVER, DONE, ABORTED = "run", "recover", "done", "aborted"


@dataclasses.dataclass(frozen=True)
class Prediction:
    """The monitor's answer at one step: ``phase`` (a name of the monitor's vocabulary),
    ``p_fail``, ``p_comp`` in [0, 1], the latency the caller waited for it and the change of the
    monitor's input frames since the last step (``rmjax.evaluation.motion``; None at its first
    step, and from a monitor that reports none)."""

    phase: str
    p_fail: float
    p_comp: float
    latency_ms: float = 0.0
    frame_change: float | None = None


@dataclasses.dataclass(frozen=True)
class Node:
    """One skill of a task graph.

    Attributes:
      skill: name of the skill the executor runs while this node is active.
      phase: monitor phase (``schema.PHASES``) that says this skill is under way.
      recovery: recovery skill on an alarm while this node is active.
      recovery_if_lost: recovery instead when the monitor reports a phase before this node's
        (None: ``recovery`` in every case).
    """

    skill: str
    phase: str
    recovery: str
    recovery_if_lost: str | None = None


@dataclasses.dataclass(frozen=True)
class TaskGraph:
    """The nominal skill chain of one task and the orchestrator's constants.

    Attributes:
      task: task name.
      nodes: skills in nominal order; their phases are distinct.
      max_recoveries: recoveries per trial before the orchestrator gives up.
      confirm_steps: consecutive steps a phase must be predicted to take an edge.
      completion_threshold: p_comp at or above which a step counts as "complete".
      completion_steps: consecutive "complete" steps that end the trial as DONE.
      rearm_steps: after a recovery, the alarm re-arms once it has cleared, or after this many
        steps of the resumed graph (the recovery did not remove the failure: try again); None:
        only once it has cleared.
      rearm_hold_steps: after a recovery, the alarm stays disarmed for this many steps of the
        resumed graph whatever the monitor says (0: none).
      skill_timeout_steps: steps a finished skill waits for the monitor's edge before the
        graph moves on without it (module docstring; 0: wait for the monitor forever).
      still_min_command: the motion gate (module docstring): the smallest |xyz| command behind a
        frame for its frame change to reach the alarm (0: every step of a running skill whose
        command was not 0).
      alarm_unconfirmed_completion: the last node's skill time-out raises an alarm instead of
        ending the trial DONE (module docstring; needs ``skill_timeout_steps`` > 0).
    """

    task: str
    nodes: tuple[Node, ...]
    max_recoveries: int = 3
    confirm_steps: int = 2
    completion_threshold: float = 0.5
    completion_steps: int = 2
    rearm_steps: int | None = 8
    rearm_hold_steps: int = 0
    skill_timeout_steps: int = 0
    still_min_command: float = 0.0
    alarm_unconfirmed_completion: bool = False

    def __post_init__(self):
        if not self.nodes:
            raise ValueError(f"task graph {self.task!r} has no nodes")
        phases = [node.phase for node in self.nodes]
        unknown = [p for p in phases if p not in schema.PHASE_TO_INDEX]
        if unknown or len(set(phases)) != len(phases):
            raise ValueError(f"task graph {self.task!r}: node phases {phases} must be distinct names "
                             f"from {schema.PHASES}")
        bad = [f"{name} {getattr(self, name)} must be >= {low}" for name, low in (
            ("max_recoveries", 0), ("rearm_hold_steps", 0), ("skill_timeout_steps", 0), ("still_min_command", 0),
            ("confirm_steps", 1), ("completion_steps", 1)) if not getattr(self, name) >= low]
        if self.alarm_unconfirmed_completion and not self.skill_timeout_steps:
            bad.append("alarm_unconfirmed_completion needs skill_timeout_steps > 0")
        if bad:
            raise ValueError(f"task graph {self.task!r}: " + "; ".join(bad))

    @property
    def phases(self) -> tuple[str, ...]:
        return tuple(node.phase for node in self.nodes)

    def node_of_phase(self, phase: str) -> int | None:
        """Index of the node whose phase is ``phase`` (None if no node has it)."""
        return self.phases.index(phase) if phase in self.phases else None

    def recovery_for(self, node: int, reported_phase: str) -> str:
        """Recovery skill on an alarm at ``node`` while the monitor reports ``reported_phase``."""
        reported = self.node_of_phase(reported_phase)
        lost = reported is not None and reported < node
        entry = self.nodes[node]
        return entry.recovery_if_lost if (lost and entry.recovery_if_lost) else entry.recovery


def motion_gate(frame_change: float | None, skill_done: bool, commanded: float | None,
                min_command: float) -> float | None:
    """The frame change the alarm gets (module docstring): None (withheld) while the skill
    reports itself finished or where the command behind the frame was none or below
    ``min_command`` (still frames of an arm not asked to move are no evidence of a jam), else
    ``frame_change``."""
    not_asked = commanded is not None and bool(motion.idle(commanded, min_command))
    return None if (skill_done or not_asked) else frame_change


class Alarm(Protocol):
    """The run's alarm rule, fed one p_fail, predicted phase and frame change per step
    (``rmjax.evaluation.calibration.AlarmState``); ``rebase()`` when the graph resumes after a
    recovery (a phase-progress alarm forgets the phase reached before it)."""

    parts: tuple[str, ...]   # what raised the alarm at the last update (e.g. "p_fail", "stillness")

    def update(self, p_fail: float, phase: str | None = None, frame_change: float | None = None) -> bool: ...

    def rebase(self) -> None: ...


class ShadowAlarm:
    """An alarm that never fires: the monitor's phase and completion drive the graph while its
    p_fail is only recorded (a shadow run, on which an operating point can be calibrated)."""

    parts: tuple[str, ...] = ()

    def update(self, p_fail: float, phase: str | None = None, frame_change: float | None = None) -> bool:
        return False

    def rebase(self) -> None:
        return None


@dataclasses.dataclass(frozen=True)
class Event:
    """One orchestrator decision: ``kind`` in edge / timeout / done / alarm / recovery / resume / give_up;
    an alarm's ``raised_by`` names the alarm parts that raised it (``Alarm.parts``, joined by "+")."""

    step: int
    kind: str
    detail: str
    raised_by: str = ""


class Orchestrator:
    """Walks a ``TaskGraph`` (module docstring). ``alarm`` None: edges only (no recovery)."""

    def __init__(self, graph: TaskGraph, alarm: Alarm | None):
        self.graph = graph
        self._alarm = alarm
        self.mode = RUN
        self.node = 0
        self.skill = graph.nodes[0].skill
        self.epoch = 0               # +1 whenever a skill (re)starts: the executor restarts it
        self.recoveries = 0
        self.events: list[Event] = []
        self._armed = True
        self._candidate: int | None = None
        self._candidate_run = 0
        self._complete_run = 0
        self._finished_run = 0       # consecutive steps the running skill has reported finished
        self._since_resume = 0
        self.frame_changes_seen: list[float | None] = []   # per monitored step, as the alarm got it
        self.declared_complete = False   # DONE on the monitor's completion rule (not a time-out or open loop)

    @property
    def finished(self) -> bool:
        return self.mode in (DONE, ABORTED)

    def _start(self, step: int, kind: str, skill: str, detail: str) -> None:
        self.skill, self.epoch = skill, self.epoch + 1
        self._candidate, self._candidate_run, self._complete_run, self._finished_run = None, 0, 0, 0
        self.events.append(Event(step, kind, detail))

    def _finish(self, step: int, mode: str, detail: str) -> None:
        self.mode = mode
        self.events.append(Event(step, "done" if mode == DONE else "give_up", detail))

    def update(self, step: int, prediction: Prediction | None, skill_done: bool,
               commanded: float | None = None) -> None:
        """Advances the graph by one control step (module docstring); ``commanded``: |xyz| of the
        command behind this step's frame (None: unknown, or before the first command)."""
        if self.finished:
            return
        if prediction is None:
            self._open_loop(step, skill_done)
            return
        if self._alarm is None:
            raise ValueError("an orchestrator without an alarm rule runs open loop: pass prediction=None")
        change = motion_gate(prediction.frame_change, skill_done, commanded, self.graph.still_min_command)
        self.frame_changes_seen.append(change)
        alarm = self._alarm.update(float(prediction.p_fail), prediction.phase, change)
        if self.mode == RECOVER:
            if skill_done:
                self._after_recovery(step, prediction)
            return
        self._since_resume += 1
        rearm_steps = self.graph.rearm_steps
        held = self._since_resume <= self.graph.rearm_hold_steps
        if not held and (not alarm or (rearm_steps is not None and self._since_resume > rearm_steps)):
            self._armed = True
        if alarm and self._armed:
            self._armed = False
            self._raise(step, prediction, "+".join(self._alarm.parts))
            return
        epoch = self.epoch
        self._follow(step, prediction)
        if self.epoch == epoch and not self.finished:
            self._time_out(step, skill_done, prediction)

    def _raise(self, step: int, prediction: Prediction, raised: str) -> None:
        """An alarm (raised by the alarm's ``raised`` parts, or "completion"): the node's recovery,
        or the end of the trial after ``max_recoveries``."""
        shown = "" if prediction.frame_change is None else f", frame change {prediction.frame_change:.2f}"
        self.events.append(Event(step, "alarm", f"{raised}: p_fail {prediction.p_fail:.2f}, phase "
                                                f"{prediction.phase!r}{shown} at {self.skill}", raised))
        if self.recoveries >= self.graph.max_recoveries:
            self._finish(step, ABORTED, f"alarm after {self.recoveries} recoveries")
            return
        self.recoveries += 1
        self.mode = RECOVER
        recovery = self.graph.recovery_for(self.node, prediction.phase)
        self._start(step, "recovery", recovery, f"{recovery} (monitor reports {prediction.phase!r})")

    def _after_recovery(self, step: int, prediction: Prediction) -> None:
        """A recovery finished: chain the node's lost-object recovery if the monitor now reports
        the object lost and it has not run yet, else resume at the reported phase's node."""
        graph, entry = self.graph, self.graph.nodes[self.node]
        reported = graph.node_of_phase(prediction.phase)
        lost = reported is not None and reported < self.node
        if lost and entry.recovery_if_lost and self.skill != entry.recovery_if_lost:
            self._start(step, "recovery", entry.recovery_if_lost,
                        f"{entry.recovery_if_lost} (monitor reports {prediction.phase!r}: object lost)")
            return
        self.node = self.node if reported is None else reported
        self.mode = RUN
        self._since_resume = 0
        self._alarm.rebase()
        self._start(step, "resume", graph.nodes[self.node].skill,
                    f"monitor reports {prediction.phase!r}: resume at {graph.nodes[self.node].skill}")

    def _follow(self, step: int, prediction: Prediction) -> None:
        """Completion and forward phase edges while a node runs."""
        graph = self.graph
        self._complete_run = self._complete_run + 1 if prediction.p_comp >= graph.completion_threshold else 0
        if self._complete_run >= graph.completion_steps:
            self.declared_complete = True
            self._finish(step, DONE, f"p_comp {prediction.p_comp:.2f}")
            return
        target = graph.node_of_phase(prediction.phase)
        if target is None or target <= self.node:
            self._candidate, self._candidate_run = None, 0
            return
        self._candidate_run = self._candidate_run + 1 if target == self._candidate else 1
        self._candidate = target
        if self._candidate_run >= graph.confirm_steps:
            self.node = target
            self._start(step, "edge", graph.nodes[target].skill,
                        f"monitor reports {prediction.phase!r}: {graph.nodes[target].skill}")

    def _time_out(self, step: int, skill_done: bool, prediction: Prediction) -> None:
        """The skill time-out (module docstring): the next node, or after the last DONE (or the
        completion alarm)."""
        timeout = self.graph.skill_timeout_steps
        self._finished_run = self._finished_run + 1 if skill_done else 0
        if not timeout or self._finished_run < timeout:
            return
        waited = f"{self.skill} finished {timeout} steps ago"
        if self.node + 1 == len(self.graph.nodes):
            if self.graph.alarm_unconfirmed_completion:
                self._raise(step, prediction, "completion")
                return
            self._finish(step, DONE, f"{waited}; the monitor did not confirm completion (time-out)")
            return
        self.node += 1
        entry = self.graph.nodes[self.node]
        self._start(step, "timeout", entry.skill, f"{waited}, the monitor did not report {entry.phase!r}: {entry.skill}")

    def _open_loop(self, step: int, skill_done: bool) -> None:
        if not skill_done:
            return
        if self.node + 1 == len(self.graph.nodes):
            self._finish(step, DONE, f"{self.skill} finished (open loop)")
            return
        self.node += 1
        self._start(step, "edge", self.graph.nodes[self.node].skill, "previous skill finished (open loop)")
