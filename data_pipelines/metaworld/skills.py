"""Meta-World skills for the closed-loop orchestrator, built from the scripted experts' controllers.

Each skill is a proportional controller toward a waypoint, with the gain, offsets and gripper
rule of the task's scripted expert (`metaworld.policies.Sawyer*V3Policy`); the expert's single
branching policy is cut into the skills of the task graph (reach, grasp, transport, place /
insert / push / press; reaching toward the object opens the gripper, which the expert only
does at reset). Unlike the expert, a skill perceives the object once, when it starts
(`start(view, recent)`: `view` is the [39] observation as perception reports it, faults
included) and then executes toward that latched target, as a conventional robot skill does: a
knocked or mis-perceived object is not followed, it needs a recovery (a new perception).

`finished(obs)` is the skill's own termination test (waypoints reached, gripper closed, ...):
the open-loop row advances on it; the monitored rows advance on the monitor instead
(`rmjax.orchestrator.graph`). Recoveries are skills too:

  * `regrasp`: open the gripper, back off for two steps against the recent commands (as
    `back_off` does: it frees an arm jammed in the last command's direction, which a straight
    move to the object need not oppose), then hover over the object, following it until it lies
    still (the object was dropped, or the grasp closed on nothing); the graph then resumes where
    the monitor says (usually reach / pick) and the next grasp perceives the object where it now
    lies;
  * `back_off`: move 5 cm against the direction the arm was commanded to go, keeping the
    gripper as it was (a jammed arm is freed by backing off; a knocked object is re-perceived
    by the skill that resumes).

Observation [39] / action [4] layout: `rollout.py` (obs[0:3] hand, obs[3] gripper opening,
obs[4:7] object, obs[36:39] goal; action xyz delta and gripper effort in [-1, 1]).
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable

import numpy as np

from rmjax.orchestrator.graph import Node, TaskGraph

_HOLE_X, _HOLE_Z = -0.35, 0.16     # peg-insert-side hole axis, as the expert uses it


def _move(hand: np.ndarray, target: np.ndarray, gain: float) -> np.ndarray:
    return np.clip(gain * (target - hand), -1.0, 1.0)


class Skill(abc.ABC):
    """One controller (a dataclass with a `name`): `start` latches its targets, then `action` /
    `finished` every control step."""

    def start(self, view: np.ndarray, recent: np.ndarray) -> None:
        """`view`: [39] perceived observation; `recent`: [n, 4] last commanded actions (n >= 0)."""
        self._steps = 0
        self._begin(np.asarray(view, np.float64), np.asarray(recent, np.float64).reshape(-1, 4))

    def action(self, obs: np.ndarray) -> np.ndarray:
        """[39] observation -> [4] command in [-1, 1]."""
        self._steps += 1
        return np.clip(np.asarray(self._act(np.asarray(obs, np.float64)), np.float64), -1.0, 1.0)

    @abc.abstractmethod
    def _begin(self, view: np.ndarray, recent: np.ndarray) -> None: ...

    @abc.abstractmethod
    def _act(self, obs: np.ndarray) -> np.ndarray: ...

    @abc.abstractmethod
    def finished(self, obs: np.ndarray) -> bool: ...


@dataclasses.dataclass
class Reach(Skill):
    """Through waypoints `object + offset` (latched at start); done when the last is reached.

    `grip_near` is commanded within `grip_radius` (3-D, m) of the latched object, `grip_far`
    elsewhere (the experts' rules)."""

    name: str
    gain: float
    offsets: tuple[tuple[float, float, float], ...]
    xy_tol: float = 0.01
    z_tol: float = 0.015
    grip_far: float = 0.0
    grip_near: float = 0.0
    grip_radius: float = 0.0

    def _begin(self, view, recent):
        self._obj = view[4:7].copy()
        self._waypoints = [self._obj + np.asarray(offset) for offset in self.offsets]
        self._index = 0

    def _reached(self, hand, index) -> bool:
        error = hand - self._waypoints[index]
        return np.linalg.norm(error[:2]) < self.xy_tol and abs(error[2]) < self.z_tol

    def _act(self, obs):
        hand = obs[:3]
        while self._index + 1 < len(self._waypoints) and self._reached(hand, self._index):
            self._index += 1
        grip = self.grip_near if np.linalg.norm(hand - self._obj) < self.grip_radius else self.grip_far
        return np.r_[_move(hand, self._waypoints[self._index], self.gain), grip]

    def finished(self, obs):
        return self._index == len(self._waypoints) - 1 and self._reached(obs[:3], self._index)


@dataclasses.dataclass
class Push(Reach):
    """`Reach`'s waypoints (skipped if the hand is already down at the last one: within 2 cm xy
    and 4 cm z), then to the latched goal with `grip_near`; done within `tol` of the goal or
    after `settle_steps` steps without moving."""

    tol: float = 0.02
    settle_steps: int = 6

    def _begin(self, view, recent):
        super()._begin(view, recent)
        self._goal = view[36:39].copy()
        error = view[:3] - self._waypoints[-1]
        self._pushing = np.linalg.norm(error[:2]) < 0.02 and abs(error[2]) < 0.04
        self._still, self._last = 0, None

    def _act(self, obs):
        hand = obs[:3]
        if self._last is not None:
            self._still = self._still + 1 if np.linalg.norm(hand - self._last) < 5e-4 else 0
        self._last = hand.copy()
        if not self._pushing:
            self._pushing = Reach.finished(self, obs)
        if not self._pushing:
            return Reach._act(self, obs)
        return np.r_[_move(hand, self._goal, self.gain), self.grip_near]

    def finished(self, obs):
        return self._pushing and (np.linalg.norm(obs[:3] - self._goal) < self.tol or self._still >= self.settle_steps)


@dataclasses.dataclass
class Grasp(Skill):
    """Align above the latched object, descend to `object + offset` until within `stop_height`
    of it (or blocked for 3 steps while descending), close (`grip` once within `grip_radius`) until the opening is below `closed_below`
    or `close_steps` passed, then lift `lift` m; done when lifted with a closed gripper."""

    name: str
    gain: float
    offset: tuple[float, float, float]
    stop_height: float
    grip: float
    grip_far: float
    grip_radius: float
    closed_below: float
    close_steps: int = 6
    lift: float = 0.08

    def _begin(self, view, recent):
        self._obj = view[4:7].copy()
        self._bottom = self._obj + np.asarray(self.offset)
        self._closing = 0
        self._lifting = False
        self._blocked = 0
        self._last_z = None

    def _act(self, obs):
        hand, opening = obs[:3], obs[3]
        grip = self.grip if np.linalg.norm(hand - self._obj) < self.grip_radius else self.grip_far
        if not self._lifting and hand[2] - self._obj[2] > self.stop_height and self._blocked < 3:
            if np.linalg.norm(hand[:2] - self._bottom[:2]) > 0.01 and hand[2] - self._obj[2] > 0.06:
                target = np.r_[self._bottom[:2], hand[2]]        # align first, at the current height
                self._last_z = None
            else:
                target = self._bottom
                if self._last_z is not None:                     # not descending: touching something
                    self._blocked = self._blocked + 1 if hand[2] > self._last_z - 5e-4 else 0
                self._last_z = hand[2]
            return np.r_[_move(hand, target, self.gain), grip]
        if not self._lifting:
            self._closing += 1
            self._lifting = opening < self.closed_below or self._closing >= self.close_steps
            if not self._lifting:
                return np.r_[0.0, 0.0, 0.0, self.grip]
        target = np.r_[self._bottom[:2], self._obj[2] + self.lift]
        return np.r_[_move(hand, target, self.gain), self.grip]

    def finished(self, obs):
        return self._lifting and obs[2] > self._obj[2] + self.lift - 0.02


@dataclasses.dataclass
class MoveTo(Skill):
    """To a point derived from the latched goal (`target(goal)`), gripper effort `grip`; done
    within `tol` of it, or after `settle_steps` control steps without moving (blocked: an
    inserted peg, a pressed button).

    `approach` (an offset from the latched object, None: none): a skill that starts more than
    `align_xy` m off the target in xy first goes to `object + approach` (until within `align_xy / 2`
    in xy and 2 cm in z) and moves on to the target from there, as the nominal chain's reach would
    have brought it: a press resumed beside the button after a recovery comes down on the button,
    not diagonally onto its housing. (4 cm: where the phase labels call the hand aligned over the
    button, so a press the monitor starts there, as in a nominal run, goes straight for it.)"""

    name: str
    gain: float
    target: Callable[[np.ndarray, np.ndarray], np.ndarray]   # (goal [3], object [3]) -> point [3]
    grip: float
    tol: float = 0.02
    settle_steps: int = 6
    approach: tuple[float, float, float] | None = None
    align_xy: float = 0.04

    def _begin(self, view, recent):
        self._target = np.asarray(self.target(view[36:39], view[4:7]), np.float64)
        off_target = np.linalg.norm(view[:2] - self._target[:2]) > self.align_xy
        self._approach = view[4:7] + np.asarray(self.approach) if (self.approach and off_target) else None
        self._still = 0
        self._last = None

    def _act(self, obs):
        hand = obs[:3]
        if self._last is not None:
            self._still = self._still + 1 if np.linalg.norm(hand - self._last) < 5e-4 else 0
        self._last = hand.copy()
        if self._approach is not None:
            error = hand - self._approach
            if np.linalg.norm(error[:2]) < self.align_xy / 2 and abs(error[2]) < 0.02:
                self._approach = None
            else:
                self._still = 0
                return np.r_[_move(hand, self._approach, self.gain), self.grip]
        return np.r_[_move(hand, self._target, self.gain), self.grip]

    def finished(self, obs):
        return self._approach is None and (np.linalg.norm(obs[:3] - self._target) < self.tol
                                           or self._still >= self.settle_steps)


def _away(recent: np.ndarray) -> np.ndarray:
    """[3] unit direction against the mean of the recent commanded xyz ([n, 4]; up when the arm
    was not commanded to move)."""
    direction = recent[:, :3].mean(axis=0) if len(recent) else np.zeros(3)
    norm = np.linalg.norm(direction)
    return -direction / norm if norm > 1e-3 else np.array([0.0, 0.0, 1.0])


@dataclasses.dataclass
class Regrasp(Skill):
    """Recovery: open the gripper, back off for `backoff_steps` control steps at `backoff_speed`
    against the recent commands (`_away`), then hover `hover` m above the object, following it,
    until it lies still (a dropped puck can roll for a second); done then (or after `max_steps`)."""

    name: str = "regrasp"
    gain: float = 10.0
    hover: float = 0.1
    max_steps: int = 60
    still_steps: int = 3
    backoff_steps: int = 2
    backoff_speed: float = 0.5

    def _begin(self, view, recent):
        self._still = 0
        self._last_obj = view[4:7].copy()
        self._away = _away(recent)

    def _target(self, obs):
        return np.r_[obs[4:6], obs[6] + self.hover]

    def _backing_off(self) -> bool:
        return self._steps <= self.backoff_steps

    def _act(self, obs):
        moved = np.linalg.norm(obs[4:7] - self._last_obj)
        self._still = self._still + 1 if moved < 1e-3 else 0
        self._last_obj = obs[4:7].copy()
        if self._backing_off():
            return np.r_[self.backoff_speed * self._away, -1.0]
        return np.r_[_move(obs[:3], self._target(obs), self.gain), -1.0]

    def finished(self, obs):
        done = (not self._backing_off() and obs[3] > 0.85
                and np.linalg.norm(obs[:3] - self._target(obs)) < 0.02 and self._still >= self.still_steps)
        return done or self._steps >= self.max_steps


@dataclasses.dataclass
class BackOff(Skill):
    """Recovery: move `distance` m against the mean of the recent commanded xyz (up when the
    arm was not commanded to move), keeping the last gripper effort; done there (or `max_steps`)."""

    name: str = "back_off"
    gain: float = 10.0
    distance: float = 0.05
    max_steps: int = 20

    def _begin(self, view, recent):
        self._target = view[:3] + self.distance * _away(recent)
        self._grip = float(recent[-1, 3]) if len(recent) else 0.0

    def _act(self, obs):
        return np.r_[_move(obs[:3], self._target, self.gain), self._grip]

    def finished(self, obs):
        return np.linalg.norm(obs[:3] - self._target) < 0.01 or self._steps >= self.max_steps


def _peg_hole(goal, obj):
    return np.array([_HOLE_X, goal[1], _HOLE_Z])


# Each task: its graph and skill factories (a fresh skill per start). Gains, offsets and grip
# rules are the scripted experts' (module docstring).
_PUCK = (-0.005, 0.0)
_FACTORIES = {
    "pick-place": {
        "reach": lambda: Reach("reach", 10.0, ((*_PUCK, 0.1),), grip_far=-1.0, grip_near=1.0, grip_radius=0.07),
        "grasp": lambda: Grasp("grasp", 10.0, (*_PUCK, 0.03), stop_height=0.05, grip=1.0, grip_far=-1.0,
                               grip_radius=0.07, closed_below=0.73),
        "transport": lambda: MoveTo("transport", 10.0, lambda goal, obj: goal, grip=1.0, tol=0.03),
        "place": lambda: MoveTo("place", 10.0, lambda goal, obj: goal, grip=1.0, tol=0.01),
    },
    "peg-insert-side": {
        "reach": lambda: Reach("reach", 25.0, ((0.0, 0.0, 0.3),), xy_tol=0.02, z_tol=0.03, grip_far=-1.0),
        "grasp": lambda: Grasp("grasp", 25.0, (0.0, 0.0, 0.0), stop_height=0.025, grip=0.6, grip_far=-1.0,
                               grip_radius=0.15, closed_below=0.0, close_steps=5, lift=0.1),
        "transport": lambda: MoveTo("transport", 25.0, lambda goal, obj: _peg_hole(goal, obj) + [0.4, 0.0, 0.0],
                                    grip=0.6, tol=0.02),
        "insert": lambda: MoveTo("insert", 25.0, _peg_hole, grip=0.6, tol=0.01),
    },
    "push": {
        "reach": lambda: Reach("reach", 10.0, ((*_PUCK, 0.2), (*_PUCK, 0.03)), xy_tol=0.015, z_tol=0.01,
                               grip_far=-1.0, grip_near=0.6, grip_radius=0.1),
        "push": lambda: Push("push", 10.0, ((*_PUCK, 0.2), (*_PUCK, 0.03)), xy_tol=0.015, z_tol=0.01,
                             grip_far=-1.0, grip_near=0.6, grip_radius=0.1),
    },
    "button-press-topdown": {
        "reach": lambda: Reach("reach", 25.0, ((0.0, 0.0, 0.1),), xy_tol=0.01, z_tol=0.02, grip_far=1.0),
        # down to the goal height (the expert's moving target, the button top, ends there)
        # (from beside the button, e.g. resumed after a back-off, first above it as the reach goes)
        "press": lambda: MoveTo("press", 25.0, lambda goal, obj: np.r_[obj[:2], goal[2]], grip=1.0, tol=0.005,
                                approach=(0.0, 0.0, 0.1)),
    },
}
_RECOVERIES = {"regrasp": Regrasp, "back_off": BackOff}

# A finished skill waits this many control steps (0.4 s at 40 Hz) for the monitor's edge before
# the graph moves on without it (TaskGraph.skill_timeout_steps).
SKILL_TIMEOUT_STEPS = 16

GRAPHS: dict[str, TaskGraph] = {
    "pick-place": TaskGraph("pick-place", (
        Node("reach", "reach", "back_off"), Node("grasp", "pick", "regrasp"),
        Node("transport", "transport", "back_off", "regrasp"), Node("place", "place", "back_off", "regrasp")),
        skill_timeout_steps=SKILL_TIMEOUT_STEPS),
    "peg-insert-side": TaskGraph("peg-insert-side", (
        Node("reach", "reach", "back_off"), Node("grasp", "pick", "regrasp"),
        Node("transport", "transport", "back_off", "regrasp"), Node("insert", "insert", "back_off", "regrasp")),
        skill_timeout_steps=SKILL_TIMEOUT_STEPS),
    "push": TaskGraph("push", (Node("reach", "reach", "back_off"), Node("push", "push", "back_off")),
                      skill_timeout_steps=SKILL_TIMEOUT_STEPS),
    "button-press-topdown": TaskGraph("button-press-topdown", (
        Node("reach", "reach", "back_off"), Node("press", "push", "back_off")),
        skill_timeout_steps=SKILL_TIMEOUT_STEPS),
}


def make_skill(task: str, name: str) -> Skill:
    """A fresh skill `name` (a node's skill or a recovery) of `task`."""
    if name in _RECOVERIES:
        return _RECOVERIES[name]()
    if task not in _FACTORIES or name not in _FACTORIES[task]:
        raise ValueError(f"task {task!r} has no skill {name!r} (skills: {sorted(_FACTORIES.get(task, {}))}, "
                         f"recoveries: {sorted(_RECOVERIES)})")
    return _FACTORIES[task][name]()


def _check_tables() -> None:
    for task, graph in GRAPHS.items():
        for node in graph.nodes:
            assert node.skill in _FACTORIES[task], (task, node.skill)
            assert {node.recovery, node.recovery_if_lost} <= set(_RECOVERIES) | {None}, (task, node)


_check_tables()
