"""Per-step labels for Meta-World episodes, computed from simulator state.

* phase: `state_phase(task, features)` reads finger-pad contacts, gripper opening, object
  displacement/lift and goal distance (`SimFeatures`, read by `rollout.read_features`). It never
  looks at the injected fault or at the expert's internal branch. `expert_phase(task, obs)`
  mirrors each scripted expert's branch logic; the agreement of the two on nominal runs is the
  sanity number quoted in README.md.
* completion: 1 from the first step whose state has `info['success']`, and it stays 1.
* failure: 1 from the first step from which the clean expert, restarted from the saved MuJoCo
  state, can no longer succeed within the episode's remaining step budget without recovering,
  i.e. without falling back below the progress already made (`regressed`); actuator
  faults that have already started stay on in that roll-out. `first_failing_index` searches for
  that step. See README.md for why this counterfactual rule rather than a state rule.

Phases are indices into `rmjax.data.schema.PHASES`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from rmjax.data import schema
from data_pipelines.metaworld.tasks import TaskSpec

P = schema.PHASE_TO_INDEX

# Geometry thresholds (metres) shared by the phase rules.
LIFT_HEIGHT = 0.01          # object counts as lifted this far above its start height
HOLD_DISTANCE = 0.05        # lifted object this close to the tool centre counts as held
NEAR_XY = 0.03              # hand this close (xy) above an object is picking / pushing it
NEAR_Z = 0.06               # ... and (pushing) at most this high above it
PLACE_RADIUS = 0.10         # held puck this close to the goal is being placed
INSERT_ALIGN = 0.03         # held peg this close (yz) to the hole axis is being inserted
HOLE_HEIGHT = 0.16          # peg-insert-side: z of the hole axis (as the expert uses it)
BUTTON_ALIGN = 0.04         # hand this close (xy) above the button is pressing it
BUTTON_DEPRESSED = 0.003    # button moved down this far counts as being pressed
# Counterfactual roll-outs: falling back this many steps below the progress made = recovery.
REGRESSION_STEPS = 6


@dataclasses.dataclass(frozen=True)
class SimFeatures:
    """What the phase rules read from the simulator at one step.

    Attributes:
      tcp: [3] tool centre point (between the finger pads).
      gripper: gripper opening (obs[3]: 1 open, ~0.44 holding a puck, ~0.29 closed).
      obj: [3] object position; obj_init: [3] its position at reset.
      goal: [3] goal position.
      pads_contact: both finger pads touch the object (MuJoCo contact force > 0).
      success: the environment's info['success'] for this state.
    """

    tcp: np.ndarray
    gripper: float
    obj: np.ndarray
    obj_init: np.ndarray
    goal: np.ndarray
    pads_contact: bool
    success: bool


def _held(f: SimFeatures) -> tuple[bool, bool]:
    lifted = f.obj[2] - f.obj_init[2] > LIFT_HEIGHT
    held = lifted and (f.pads_contact or np.linalg.norm(f.tcp - f.obj) < HOLD_DISTANCE)
    return held, lifted


def _above(f: SimFeatures, xy: float = NEAR_XY) -> bool:
    """Hand aligned (xy) above the object, at any height: descending to pick it."""
    return np.linalg.norm(f.tcp[:2] - f.obj[:2]) < xy


def _near_above(f: SimFeatures, xy: float = NEAR_XY) -> bool:
    return _above(f, xy) and (f.tcp[2] - f.obj[2] < NEAR_Z)


def state_phase(task: TaskSpec, f: SimFeatures) -> int:
    """Phase index (into `schema.PHASES`) of one simulator state of a monitor task."""
    if task.name == "pick-place":
        held, _ = _held(f)
        if held:
            return P["place"] if np.linalg.norm(f.obj - f.goal) < PLACE_RADIUS else P["transport"]
        return P["pick"] if (_above(f) or f.pads_contact) else P["reach"]
    if task.name == "peg-insert-side":
        held, _ = _held(f)
        if held:
            hole_yz = np.array([f.goal[1], HOLE_HEIGHT])
            aligned = np.linalg.norm(f.obj[1:] - hole_yz) < INSERT_ALIGN
            return P["insert"] if (aligned or f.success) else P["transport"]
        return P["pick"] if (_above(f, xy=0.04) or f.pads_contact) else P["reach"]
    if task.name == "push":
        moved = np.linalg.norm(f.obj[:2] - f.obj_init[:2]) > 0.01
        close = np.linalg.norm(f.tcp[:2] - f.obj[:2]) < 0.05
        if _near_above(f) or f.pads_contact or (moved and close):
            return P["push"]
        return P["reach"]
    if task.name == "button-press-topdown":
        if f.success:
            return P["none"]
        aligned = np.linalg.norm(f.tcp[:2] - f.obj[:2]) < BUTTON_ALIGN
        pressed = f.obj_init[2] - f.obj[2] > BUTTON_DEPRESSED
        return P["push"] if (aligned or pressed) else P["reach"]
    raise ValueError(f"task {task.name!r} has no phase rules (not a monitor task)")


def expert_phase(task: TaskSpec, obs: np.ndarray, success: bool) -> int:
    """Phase implied by the branch the scripted expert takes on [39] observation `obs`.

    Mirrors `metaworld.policies.<Task>Policy._desired_pos`; branches map to phases as in
    README.md.
    """
    hand, gripper, obj, goal = obs[:3], obs[3], obs[4:7], obs[36:39]
    if task.name == "pick-place":
        puck = obj + np.array([-0.005, 0.0, 0.0])
        if np.linalg.norm(hand[:2] - puck[:2]) > 0.02:
            return P["reach"]
        if (abs(hand[2] - puck[2]) > 0.05 and puck[2] < 0.04) or gripper > 0.73:
            return P["pick"]
        return P["place"] if np.linalg.norm(obj - goal) < PLACE_RADIUS else P["transport"]
    if task.name == "peg-insert-side":
        hole = np.array([-0.35, goal[1], HOLE_HEIGHT])
        if np.linalg.norm(hand[:2] - obj[:2]) > 0.04:
            return P["reach"]
        if abs(hand[2] - obj[2]) > 0.025:
            return P["pick"]
        if np.linalg.norm(obj[1:] - hole[1:]) > 0.03:
            return P["transport"]
        return P["insert"]
    if task.name == "push":
        puck = obj + np.array([-0.005, 0.0, 0.0])
        if np.linalg.norm(hand[:2] - puck[:2]) > 0.02 or abs(hand[2] - puck[2]) > 0.04:
            return P["reach"]
        return P["push"]
    if task.name == "button-press-topdown":
        if success:
            return P["none"]
        return P["reach"] if np.linalg.norm(hand[:2] - obj[:2]) > 0.04 else P["push"]
    raise ValueError(f"task {task.name!r} has no expert branch mirror (not a monitor task)")


def completion_labels(success: np.ndarray) -> np.ndarray:
    """[T] bool success per step -> [T] int32, 1 from the first success on."""
    return (np.cumsum(np.asarray(success, dtype=np.int64)) > 0).astype(np.int32)


def progress_ranks(task: TaskSpec, phases: np.ndarray) -> np.ndarray:
    """[T] phase indices -> [T] furthest rank in the task's phase order reached so far.

    A phase counts once it held for `REGRESSION_STEPS` consecutive steps (so boundary
    flicker does not count as progress).
    """
    ranks = np.array([task.phase_rank(int(p)) for p in phases])
    progress = np.zeros_like(ranks)
    best, run = 0, 0
    for t, rank in enumerate(ranks):
        run = run + 1 if t > 0 and rank == ranks[t - 1] else 1
        if run >= REGRESSION_STEPS:
            best = max(best, rank)
        progress[t] = best
    return progress


def recovery_rank(task: TaskSpec) -> int:
    """Rank from which falling back counts as a recovery: once the object was held
    (transport) for pick tasks, once pushing/pressing started for the others. Re-aligning
    before the grasp is ordinary approach, not recovery."""
    return task.phases.index("transport") if "transport" in task.phases else 1


def regressed(task: TaskSpec, phases: np.ndarray, progress: int) -> bool:
    """True when a roll-out's phases fall below `progress` (at least `recovery_rank`) for
    `REGRESSION_STEPS` consecutive steps."""
    if progress < recovery_rank(task):
        return False
    run = 0
    for p in phases:
        run = run + 1 if task.phase_rank(int(p)) < progress else 0
        if run >= REGRESSION_STEPS:
            return True
    return False


def first_failing_index(failed: Callable[[int], bool], num_steps: int) -> int | None:
    """Smallest index t in [0, num_steps) with failed(t), or None.

    Assumes failure is absorbing (failed(t) implies failed(t') for t' > t), true for the
    persistent faults and lost objects injected here (README.md). Binary search:
    ~log2(num_steps) calls.
    """
    if num_steps == 0 or not failed(num_steps - 1):
        return None
    low, high = 0, num_steps - 1          # failed(high) is True
    while low < high:
        mid = (low + high) // 2
        if failed(mid):
            high = mid
        else:
            low = mid + 1
    return low


def failure_labels(first_failing: int | None, num_steps: int) -> np.ndarray:
    """[T] int32 failure labels: 1 from `first_failing` on."""
    labels = np.zeros(num_steps, np.int32)
    if first_failing is not None:
        labels[first_failing:] = 1
    return labels
