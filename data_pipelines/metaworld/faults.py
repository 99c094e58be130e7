"""Failure injection for Meta-World roll-outs: what goes wrong, when, and how it acts.

A `FaultPlan` (drawn once per episode from its seed) becomes a `FaultInjector` that the
roll-out consults at every simulator step. Faults act at four places:

  * the expert's view (`policy_obs`): `missed_grasp` shifts the object position the expert
    sees by a few cm, so it aligns beside the object and closes on nothing;
  * the expert's command (`policy_action`): `action_noise` adds Gaussian noise (the stored
    action is this commanded action);
  * the robot (`actuator_action`, an actuator fault the command does not show): `arm_stall`
    freezes the arm (xyz delta 0), `drop` forces the gripper open mid-transport;
  * the world (`apply_impulse`): `knocked_away` gives the object a hard shove when the hand
    comes close.

`transient` episodes get a short, mild version (a 8-16 step stall, a 10-step noise burst or a
gentle nudge) that the expert absorbs. Onsets are triggered from simulator state (the
state-derived phase, the hand-object distance), never from the labels, and the labels never
read the plan: `labels.py` derives phase/failure/completion from simulator state and
counterfactual roll-outs. Actuator faults are the only part that a counterfactual roll-out
keeps (a frozen arm stays frozen for the rest of its window); the expert-side errors are what
the clean expert replaces.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rmjax.data import schema

ACTUATOR_NONE, ACTUATOR_FREEZE_ARM, ACTUATOR_OPEN_GRIPPER = "none", "freeze_arm", "open_gripper"
_FOREVER = 10**9


@dataclasses.dataclass(frozen=True)
class FaultPlan:
    """What to inject into one episode (all numbers drawn from the episode seed).

    Attributes:
      failure_type: one of `schema.FAILURE_TYPES`.
      trigger_phase: phase name at which a triggered fault starts ('' = at step 0).
      trigger_delay: simulator steps between reaching `trigger_phase` and the onset.
      duration: simulator steps the fault lasts (None = to the end of the episode).
      actuator: ACTUATOR_* mode for actuator faults.
      noise_sigma: std of Gaussian noise added to every action component.
      grasp_offset: [2] xy shift (m) of the object position the expert sees.
      knock_velocity: [3] object velocity (m/s) set when the hand comes within
        `knock_distance` of the object.
    """

    failure_type: str = "none"
    trigger_phase: str = ""
    trigger_delay: int = 0
    duration: int | None = None
    actuator: str = ACTUATOR_NONE
    noise_sigma: float = 0.0
    grasp_offset: tuple[float, float] = (0.0, 0.0)
    knock_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    knock_distance: float = 0.0

    def __post_init__(self):
        if self.failure_type not in schema.FAILURE_TYPES:
            raise ValueError(f"FaultPlan.failure_type {self.failure_type!r} not in "
                             f"{schema.FAILURE_TYPES}")


def _unit_xy(rng: np.random.Generator) -> np.ndarray:
    angle = rng.uniform(0.0, 2.0 * np.pi)
    return np.array([np.cos(angle), np.sin(angle)])


def draw_fault_plan(failure_type: str, task_phases: tuple[str, ...],
                    rng: np.random.Generator, *, attempt: int = 0,
                    free_object: bool = True) -> FaultPlan:
    """Draws the parameters of one injected fault for a task with the given phase order.

    Args:
      failure_type: one of `schema.FAILURE_TYPES`.
      task_phases: the task's nominal phase order (`TaskSpec.phases`).
      rng: the episode's generator (the plan is a pure function of its state).
      attempt: retry number; a failure that did not make the episode fail is redrawn
        harsher (noise sigma grows with it).
      free_object: the object can be shoved (False for a fixed button).
    """
    # Phases a stall can hit while the task is still undone (not the final one of several).
    moving_phases = [p for p in task_phases if p not in ("reach", "none")]
    moving_phases = moving_phases[:-1] if len(moving_phases) > 1 else moving_phases
    if failure_type == "none":
        return FaultPlan()
    if failure_type == "drop":
        if "transport" not in task_phases:
            raise ValueError(f"'drop' needs a transport phase, task has {task_phases}")
        return FaultPlan("drop", trigger_phase="transport", trigger_delay=int(rng.integers(2, 8)),
                         actuator=ACTUATOR_OPEN_GRIPPER)
    if failure_type == "missed_grasp":
        # Pressing misses only with a larger offset (the button cap is ~4 cm wide).
        radius = rng.uniform(0.08, 0.10) if "pick" not in task_phases else rng.uniform(0.025, 0.04)
        return FaultPlan("missed_grasp", grasp_offset=tuple(radius * _unit_xy(rng)))
    if failure_type == "arm_stall":
        return FaultPlan("arm_stall", trigger_phase=str(rng.choice(moving_phases)),
                         trigger_delay=int(rng.integers(0, 6)), actuator=ACTUATOR_FREEZE_ARM)
    if failure_type == "action_noise":
        return FaultPlan("action_noise", noise_sigma=float(rng.uniform(1.0, 1.5)) * (1 + attempt))
    if failure_type == "knocked_away":
        if not free_object:
            raise ValueError("'knocked_away' needs a free object")
        direction = _unit_xy(rng)
        speed = rng.uniform(2.0, 3.0)
        return FaultPlan("knocked_away", knock_distance=0.08,
                         knock_velocity=(*(speed * direction), 1.0))
    if failure_type == "transient":
        kind = rng.choice(["stall", "noise", "nudge"] if free_object else ["stall", "noise"])
        if kind == "stall":
            return FaultPlan("transient", trigger_phase=str(rng.choice(moving_phases)),
                             duration=int(rng.integers(8, 17)), actuator=ACTUATOR_FREEZE_ARM)
        if kind == "noise":
            return FaultPlan("transient", trigger_phase=str(rng.choice(task_phases[:2])),
                             duration=10, noise_sigma=0.6)
        return FaultPlan("transient", knock_distance=0.15,
                         knock_velocity=(*(0.25 * _unit_xy(rng)), 0.0))
    raise ValueError(f"unknown failure type {failure_type!r}")


@dataclasses.dataclass(frozen=True)
class ActuatorWindow:
    """An actuator fault active on simulator steps [start, end)."""

    mode: str
    start: int
    end: int

    def apply(self, action: np.ndarray, sim_step: int) -> np.ndarray:
        if not self.start <= sim_step < self.end:
            return action
        action = action.copy()
        if self.mode == ACTUATOR_FREEZE_ARM:
            action[:3] = 0.0
        elif self.mode == ACTUATOR_OPEN_GRIPPER:
            action[3] = -1.0
        return action


class FaultInjector:
    """Runs a `FaultPlan` through one episode (stateful: onset time, knock done)."""

    def __init__(self, plan: FaultPlan, noise_seed: int):
        self.plan = plan
        self._noise = np.random.default_rng(noise_seed)
        self._phase_reached_at: int | None = 0 if not plan.trigger_phase else None
        self.knocked_at: int | None = None

    @property
    def onset(self) -> int | None:
        """Simulator step at which the fault starts (None until triggered)."""
        if self._phase_reached_at is None:
            return None
        return self._phase_reached_at + self.plan.trigger_delay

    def _active(self, sim_step: int) -> bool:
        onset = self.onset
        if onset is None or sim_step < onset:
            return False
        return self.plan.duration is None or sim_step < onset + self.plan.duration

    def observe(self, sim_step: int, phase_name: str) -> None:
        """Feeds the state-derived phase of the current step (arms phase triggers)."""
        if self._phase_reached_at is None and phase_name == self.plan.trigger_phase:
            self._phase_reached_at = sim_step

    def policy_obs(self, obs: np.ndarray) -> np.ndarray:
        """[39] observation as the expert sees it."""
        if not any(self.plan.grasp_offset):
            return obs
        obs = obs.copy()
        obs[4:6] += self.plan.grasp_offset
        return obs

    def policy_action(self, action: np.ndarray, sim_step: int) -> np.ndarray:
        """[4] commanded action (clipped to [-1, 1]) after expert-side faults."""
        if self.plan.noise_sigma > 0 and self._active(sim_step):
            action = action + self._noise.normal(0.0, self.plan.noise_sigma, size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def actuator_window(self) -> ActuatorWindow | None:
        """The actuator fault as a window, once it has started (None otherwise)."""
        if self.plan.actuator == ACTUATOR_NONE or self.onset is None:
            return None
        end = _FOREVER if self.plan.duration is None else self.onset + self.plan.duration
        return ActuatorWindow(self.plan.actuator, self.onset, end)

    def actuator_action(self, action: np.ndarray, sim_step: int) -> np.ndarray:
        """[4] action the robot executes."""
        window = self.actuator_window()
        return action if window is None else window.apply(action, sim_step)

    def knock_due(self, hand_object_distance: float, sim_step: int) -> bool:
        """True once, when the hand first comes within the knock distance of the object."""
        if self.knocked_at is not None or self.plan.knock_distance <= 0:
            return False
        if hand_object_distance < self.plan.knock_distance:
            self.knocked_at = sim_step
            return True
        return False
