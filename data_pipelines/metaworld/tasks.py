"""Meta-World task specs: instructions, scripted experts, phase sequences and corpus membership.

Each `TaskSpec` names one Meta-World v3 environment, its scripted expert, the language
instruction stored with every step, the phase sequence a nominal run goes through (indices into
the shared `rmjax.data.schema.PHASES` vocabulary; `labels.py` derives the phase of each step
from simulator state) and the failure injections that make sense for it.

Corpora (as in the paper's "Data and Tasks"):
  * pre-training: 12 tasks, including pick-place and peg-insert-side (like Reel Packing and
    Component Insertion), excluding the two monitor tasks below that are absent from it;
  * monitor (labelled): pick-place, peg-insert-side, push, button-press-topdown; push and
    button-press-topdown (like Toolbox Sorting and Humanoid Grasping) are absent from
    pre-training.
"""

from __future__ import annotations

import dataclasses

from rmjax.data import schema


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One Meta-World task as rmjax uses it.

    Attributes:
      name: short task name, e.g. 'pick-place' (the stored `episode_metadata/task`).
      env_name: Meta-World v3 environment name.
      policy: class name in `metaworld.policies` of the scripted expert.
      instruction: language instruction stored with every step.
      phases: nominal phase order (names from `schema.PHASES`); None for tasks used only
        unlabelled in pre-training.
      max_steps: simulator-step budget of one episode (80 Hz steps; the expert needs ~0.6x).
      object_geom: MuJoCo geom of the manipulated object (contacts, knocks); monitor tasks only.
      failures: failure types (from `schema.FAILURE_TYPES`) that apply to this task.
    """

    name: str
    env_name: str
    policy: str
    instruction: str
    max_steps: int
    object_geom: str | None = None
    phases: tuple[str, ...] | None = None
    failures: tuple[str, ...] = ()

    @property
    def labelled(self) -> bool:
        return self.phases is not None

    def phase_rank(self, phase: int) -> int:
        """Position of a `schema.PHASES` index in this task's phase order (-1 if absent)."""
        name = schema.PHASES[phase]
        return self.phases.index(name) if name in self.phases else -1


_PICK_FAILURES = ("drop", "missed_grasp", "arm_stall", "action_noise", "knocked_away")

TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        # --- monitor tasks (labelled) -----------------------------------------------------
        TaskSpec("pick-place", "pick-place-v3", "SawyerPickPlaceV3Policy",
                 "pick up the puck and move it to the blue goal", max_steps=110,
                 object_geom="objGeom",
                 phases=("reach", "pick", "transport", "place"), failures=_PICK_FAILURES),
        TaskSpec("peg-insert-side", "peg-insert-side-v3", "SawyerPegInsertionSideV3Policy",
                 "pick up the peg and insert it sideways into the hole", max_steps=180,
                 object_geom="peg",
                 phases=("reach", "pick", "transport", "insert"), failures=_PICK_FAILURES),
        TaskSpec("push", "push-v3", "SawyerPushV3Policy",
                 "push the puck to the blue goal", max_steps=120, object_geom="objGeom",
                 phases=("reach", "push"),
                 failures=("missed_grasp", "arm_stall", "action_noise", "knocked_away")),
        TaskSpec("button-press-topdown", "button-press-topdown-v3",
                 "SawyerButtonPressTopdownV3Policy",
                 "press the button down from above", max_steps=120, object_geom="btnGeom",
                 phases=("reach", "push", "none"),
                 failures=("missed_grasp", "arm_stall", "action_noise")),
        # --- pre-training only (unlabelled) -----------------------------------------------
        TaskSpec("reach", "reach-v3", "SawyerReachV3Policy",
                 "move the gripper to the goal", max_steps=90),
        TaskSpec("drawer-open", "drawer-open-v3", "SawyerDrawerOpenV3Policy",
                 "open the drawer", max_steps=140),
        TaskSpec("door-open", "door-open-v3", "SawyerDoorOpenV3Policy",
                 "open the door", max_steps=140),
        TaskSpec("pick-place-wall", "pick-place-wall-v3", "SawyerPickPlaceWallV3Policy",
                 "pick up the puck, lift it over the wall and move it to the goal",
                 max_steps=160),
        TaskSpec("bin-picking", "bin-picking-v3", "SawyerBinPickingV3Policy",
                 "move the cube into the other bin", max_steps=200),
        TaskSpec("shelf-place", "shelf-place-v3", "SawyerShelfPlaceV3Policy",
                 "place the block on the shelf", max_steps=150),
        TaskSpec("hammer", "hammer-v3", "SawyerHammerV3Policy",
                 "hammer the nail in", max_steps=130),
        TaskSpec("assembly", "assembly-v3", "SawyerAssemblyV3Policy",
                 "put the ring onto the peg", max_steps=150),
        TaskSpec("disassemble", "disassemble-v3", "SawyerDisassembleV3Policy",
                 "pull the ring off the peg", max_steps=200),
        TaskSpec("window-open", "window-open-v3", "SawyerWindowOpenV3Policy",
                 "slide the window open", max_steps=150),
    )
}

MONITOR_TASKS: tuple[str, ...] = ("pick-place", "peg-insert-side", "push", "button-press-topdown")
# Present in pre-training (like the paper's Reel Packing / Component Insertion) ...
PRETRAIN_TASKS: tuple[str, ...] = (
    "pick-place", "peg-insert-side", "reach", "drawer-open", "door-open", "pick-place-wall",
    "bin-picking", "shelf-place", "hammer", "assembly", "disassemble", "window-open",
)
# ... and absent from it (like Toolbox Sorting / Humanoid Grasping).
UNSEEN_MONITOR_TASKS: tuple[str, ...] = tuple(t for t in MONITOR_TASKS if t not in PRETRAIN_TASKS)


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ValueError(f"unknown Meta-World task {name!r}; known: {sorted(TASKS)}")
    return TASKS[name]


def _check_tables() -> None:
    for spec in TASKS.values():
        for phase in spec.phases or ():
            assert phase in schema.PHASE_TO_INDEX, (spec.name, phase)
        for failure in spec.failures:
            assert failure in schema.FAILURE_TYPES, (spec.name, failure)
    assert len(UNSEEN_MONITOR_TASKS) == 2


_check_tables()
