"""Closed-loop trials in Meta-World: skills on a task graph, recoverable faults, ground truth.

A trial plays one task under one injected fault (or none) with an `Orchestrator` that reads a
monitor each control step (`rmjax.orchestrator`): the open-loop row (no monitor; each skill
starts when the previous one finished), the rmjax row (a bundle, in process or over HTTP) and
the oracle row (the simulator's own phase rules, success flag and failure truth as the monitor).
The oracle_hold row is the oracle without its success flag (p_comp 0): phases and alarms as the
oracle's, but the completion is never confirmed, so a trial that succeeds ends in the hold of its
last skill to its time-out, as the monitored graph holds it while its monitor does not yet
confirm the completion (the chain corpus's `oracle_hold` row).

Faults (`trial_fault`): the benchmark's injectors (`faults.py`, same trigger rules and
parameters where they can be overcome) in a form a recovery can physically overcome:

  * drop: the grip gives way for 10-20 simulator steps, 2-7 steps into transport (a slip);
    after it the gripper obeys again, so a re-grasp can succeed;
  * missed_grasp: perception reports the object 2.5-4 cm off (8-10 cm for push / press) until
    the first recovery (which perceives again); the skill latches the wrong target;
  * arm_stall: a jam: from 0-12 steps into a moving phase, the arm does not move in any
    direction that does not back off from the one it was commanded at the jam's onset; two
    steps of backing off free it. A controller that keeps pushing stays stuck;
  * action_noise: a burst of sigma 1.0-1.5 noise on the commands for 16-40 steps at a random
    time in a random phase (a failure only if it throws the task off);
  * knocked_away: a shove of 0.5-0.9 m/s along the table when the hand comes within 3-8 cm
    of the object (it slides out from under the hand, but stays on the table).

Ground truth (`Trial.truth`): the nominal skill chain is continued from the current state in a
copy of the simulator (the running skill with its latched targets, the remaining skills
perceiving correctly; only faults already under way persist: a jam, a slip window) for the
task's step budget; truth = 1 when it cannot complete the task — the plan needs a recovery.
It is evaluated at every skill start and every `truth_stride` control steps while 0 (a 1
persists until the orchestrator starts another skill), carried through a recovery, and every
change is bisected afterwards to the exact step (`_Truth`). The orchestrator never sees it;
scoring (`rmjax.orchestrator.scoring`) and the oracle row (which sees the carried value, so it
may lag by up to `truth_stride - 1` steps) do.

Recorded trials (`run_trial(record=True)`, `chain_episode`) are the chain corpus's episodes
(`generate.py`, `--corpora chain`): the frames, robot states and commands of a trial labelled
with its truth from where the frames can show it (`_Truth.visible`), so a monitor can be
trained on what it sees in the loop.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import logging
import time
from typing import Protocol

import numpy as np

from rmjax.data import schema
from rmjax.orchestrator import graph as graph_lib
from data_pipelines.metaworld import faults as faults_lib
from data_pipelines.metaworld import labels as labels_lib
from data_pipelines.metaworld import render, skills
from data_pipelines.metaworld.rollout import SIM_DT, TaskEnv
from data_pipelines.metaworld.tasks import TaskSpec, get_task

RECENT_COMMANDS = 5        # commands a back-off averages over
LAYOUT_ATTEMPTS = 4        # layouts tried until the nominal skill chain succeeds
BUDGET_FACTOR = 3.0        # a trial may take this many times the task's nominal step budget
# Rows whose "monitor" is the simulator's truth (the oracle_hold row never confirms completion),
# and those with no monitor client at all (no camera frames).
ORACLE_ROWS = ("oracle", "oracle_hold")
SIMULATOR_ROWS = ("open_loop",) + ORACLE_ROWS


# --------------------------------------------------------------------------------------------
# Faults a recovery can overcome
# --------------------------------------------------------------------------------------------


def trial_fault(failure_type: str, task: TaskSpec, rng: np.random.Generator) -> faults_lib.FaultPlan:
    """The closed-loop version of a benchmark fault (module docstring), drawn from ``rng``."""
    plan = faults_lib.draw_fault_plan(failure_type, task.phases, rng, free_object=task.name != "button-press-topdown")
    if failure_type == "drop":
        return dataclasses.replace(plan, duration=int(rng.integers(10, 21)))
    if failure_type == "arm_stall":
        return dataclasses.replace(plan, trigger_delay=int(rng.integers(0, 13)))
    if failure_type == "action_noise":
        return dataclasses.replace(plan, trigger_phase=str(rng.choice(task.phases)),
                                   trigger_delay=int(rng.integers(0, 10)), duration=int(rng.integers(16, 41)),
                                   noise_sigma=float(rng.uniform(1.0, 1.5)))
    if failure_type == "knocked_away":
        angle = rng.uniform(0.0, 2.0 * np.pi)
        speed = rng.uniform(0.5, 0.9)
        return dataclasses.replace(plan, knock_distance=float(rng.uniform(0.03, 0.08)),
                                   knock_velocity=(speed * np.cos(angle), speed * np.sin(angle), 0.0))
    return plan


class RecoverableFaults:
    """A ``FaultInjector`` with the closed-loop semantics: a jam freed by backing off, a
    perception error until the first recovery. ``persistent(step)``: a copy in which only the
    faults already under way act (no noise, perception error, knock, or later onset)."""

    def __init__(self, plan: faults_lib.FaultPlan, noise_seed: int):
        self.plan = plan
        self._injector = faults_lib.FaultInjector(plan, noise_seed)
        self._jam_direction: np.ndarray | None = None
        self._backing_off = 0
        self.jam_released_at: int | None = None
        self.perception_error = bool(any(plan.grasp_offset))
        self._clean = False
        self._started = True

    @property
    def onset(self) -> int | None:
        """Simulator step the fault started at (the knock for knocked_away; None: not (yet))."""
        if self.plan.failure_type == "none":
            return None
        return self._injector.knocked_at if self.plan.knock_distance > 0 else self._injector.onset

    def observe(self, sim_step: int, phase_name: str) -> None:
        self._injector.observe(sim_step, phase_name)

    def perceive(self, obs: np.ndarray) -> np.ndarray:
        return self._injector.policy_obs(obs) if (self.perception_error and not self._clean) else obs

    def recovered(self) -> None:
        """A recovery started: the next perception is a fresh, correct one."""
        self.perception_error = False

    def command(self, action: np.ndarray, sim_step: int) -> np.ndarray:
        if self._clean:
            return np.clip(action, -1.0, 1.0).astype(np.float32)
        return self._injector.policy_action(action, sim_step)

    def knock_due(self, distance: float, sim_step: int) -> bool:
        return not self._clean and self._injector.knock_due(distance, sim_step)

    def actuate(self, command: np.ndarray, sim_step: int) -> np.ndarray:
        if not self._started:
            return command
        if self.plan.actuator != faults_lib.ACTUATOR_FREEZE_ARM:
            return self._injector.actuator_action(command, sim_step)
        onset = self._injector.onset
        if onset is None or sim_step < onset or self.jam_released_at is not None:
            return command
        if self._jam_direction is None:
            self._jam_direction = np.asarray(command[:3], np.float64).copy()
        backing = float(np.dot(command[:3], self._jam_direction)) < 0.0 if np.any(self._jam_direction) \
            else command[2] > 0
        self._backing_off = self._backing_off + 1 if backing else 0
        if self._backing_off >= 2:
            self.jam_released_at = sim_step
        if backing:
            return command
        jammed = command.copy()
        jammed[:3] = 0.0
        return jammed

    def persistent(self, sim_step: int) -> "RecoverableFaults":
        twin = copy.deepcopy(self)
        twin._clean = True
        onset = self._injector.onset
        twin._started = onset is not None and onset <= sim_step and self.plan.actuator != faults_lib.ACTUATOR_NONE
        return twin


# --------------------------------------------------------------------------------------------
# The simulator in the loop
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _WorldState:
    env: object
    faults: RecoverableFaults
    sim_step: int
    recent: collections.deque


class World:
    """One task's environment in the loop: faults, control rate, cameras, snapshots.

    Args:
      task: a monitor task (`tasks.MONITOR_TASKS`).
      cameras, image_size: what the monitor is shown (empty: no rendering).
      action_repeat: simulator steps per control step.
      film_camera, film_size: an extra camera for filmstrips (None: no filming).
    """

    def __init__(self, task: TaskSpec, cameras: tuple[str, ...] = (), image_size: int = 64, action_repeat: int = 2,
                 film_camera: str | None = None, film_size: int = 160):
        if task.name not in skills.GRAPHS:
            raise ValueError(f"task {task.name!r} has no closed-loop graph (tasks: {sorted(skills.GRAPHS)})")
        self.task = task
        self.env = TaskEnv(task)
        self.env.env.max_path_length = 10**9   # trials and their ground-truth roll-outs run past 500 steps
        self.action_repeat = int(action_repeat)
        self.cameras = tuple(cameras)
        self.image_size = int(image_size)
        self._rig = render.CameraRig(self.env.model, self.env.data, self.cameras, image_size) if cameras else None
        self._film = (render.CameraRig(self.env.model, self.env.data, (film_camera,), film_size)
                      if film_camera else None)
        self.faults = RecoverableFaults(faults_lib.FaultPlan(), 0)
        self.sim_step = 0
        self.reward = 0.0      # Meta-World's dense reward after the last control step
        self.recent: collections.deque = collections.deque(maxlen=RECENT_COMMANDS)
        self.layouts: dict[int, int] = {}    # trial seed -> its layout seed (`nominal_layout`)

    @property
    def control_period_ms(self) -> float:
        return 1000.0 * SIM_DT * self.action_repeat

    @property
    def obs(self) -> np.ndarray:
        return self.env.obs

    @property
    def success(self) -> bool:
        return self.env.success

    def reset(self, layout_seed: int, faults: RecoverableFaults) -> None:
        self.env.reset(layout_seed)
        self.faults, self.sim_step, self.reward = faults, 0, 0.0
        self.recent.clear()
        self._observe()

    def _observe(self) -> None:
        self.faults.observe(self.sim_step, schema.PHASES[self.phase()])

    def phase(self) -> int:
        """The simulator's phase (`labels.state_phase`) of the current state."""
        return labels_lib.state_phase(self.task, self.env.features())

    def perceive(self) -> np.ndarray:
        return self.faults.perceive(self.env.obs)

    def frames(self) -> dict[str, np.ndarray]:
        return self._rig.render()

    def film_frame(self) -> np.ndarray | None:
        return None if self._film is None else next(iter(self._film.render().values()))

    def step(self, action: np.ndarray) -> None:
        """One control step: the command (noise added) held for ``action_repeat`` simulator steps."""
        command = self.faults.command(np.asarray(action, np.float64), self.sim_step)
        self.recent.append(command.astype(np.float64))
        for _ in range(self.action_repeat):
            if self.task.object_geom and self.faults.knock_due(self.env.hand_object_distance(), self.sim_step):
                self.env.knock(self.faults.plan.knock_velocity)
            self.reward = self.env.step(self.faults.actuate(command, self.sim_step))
            self.sim_step += 1
            self._observe()

    def save(self) -> _WorldState:
        return _WorldState(self.env.snapshot(), copy.deepcopy(self.faults), self.sim_step, copy.copy(self.recent))

    def load(self, state: _WorldState) -> None:
        self.env.restore(state.env)
        self.faults, self.sim_step = copy.deepcopy(state.faults), state.sim_step
        self.recent = copy.copy(state.recent)

    def close(self) -> None:
        for rig in (self._rig, self._film):
            if rig is not None:
                rig.close()


def _start(skill: skills.Skill, world: World) -> skills.Skill:
    skill.start(world.perceive(), np.array(world.recent).reshape(-1, 4))
    return skill


STUCK_STEPS = 10           # a ground-truth roll-out in which nothing moved for this long has failed
DIVERGENCE_M = 0.03        # the hand this far from where a correct plan would take it: a visible error


def plan_fails(world: World, running: skills.Skill | None, node: int, budget: int,
               hand_path: list | None = None) -> bool:
    """Ground truth at the current state: True if the nominal chain — ``running`` (a started
    skill of node ``node``, copied; None: start node ``node`` afresh) then the later nodes —
    cannot complete the task within ``budget`` control steps, with only the faults under way.
    A roll-out in which neither hand nor object moved 1 mm in ``STUCK_STEPS`` steps has failed.
    ``hand_path``: a list the roll-out's hand position [3] at each of its steps is appended to."""
    graph = skills.GRAPHS[world.task.name]
    state = world.save()
    world.faults = world.faults.persistent(world.sim_step)
    try:
        skill = copy.deepcopy(running) if running is not None else _start(
            skills.make_skill(world.task.name, graph.nodes[node].skill), world)
        positions = collections.deque(maxlen=STUCK_STEPS + 1)
        for _ in range(budget):
            if world.success:
                return False
            positions.append(np.r_[world.obs[:3], world.obs[4:7]])
            if hand_path is not None:
                hand_path.append(world.obs[:3].copy())
            if len(positions) > STUCK_STEPS and np.abs(positions[-1] - positions[0]).max() < 1e-3:
                return True
            if node + 1 < len(graph.nodes) and skill.finished(world.obs):
                node += 1
                skill = _start(skills.make_skill(world.task.name, graph.nodes[node].skill), world)
            world.step(skill.action(world.obs))
        return not world.success
    finally:
        world.load(state)


class _Truth:
    """The ground truth of one trial: evaluated whenever a skill (re)started and, while it is 0,
    every ``stride`` control steps; carried in between (and through a recovery). ``refined()``
    then bisects every change between two evaluations over the recorded states, for exact
    event bounds."""

    def __init__(self, world: World, stride: int):
        self._world = world
        self._stride = stride
        self._budget = world.task.max_steps // world.action_repeat
        self.values: list[int] = []
        self._evaluated: list[bool] = []
        self._records: list[tuple | None] = []

    def observe(self, step: int, skill: skills.Skill, node: int, recovering: bool, restarted: bool) -> int:
        record = None if recovering else (self._world.save(), copy.deepcopy(skill), node)
        self._records.append(record)
        # A plan that fails keeps failing until the orchestrator starts another skill (faults
        # only get worse and the roll-out from here is the rest of the earlier one), so a 1 is
        # carried until a restart.
        due = not self.values or (record is not None and (restarted or (step % self._stride == 0
                                                                         and self.values[-1] == 0)))
        value = self._evaluate(record) if due else self.values[-1]
        self.values.append(value)
        self._evaluated.append(due)
        return value

    def _evaluate(self, record: tuple | None, fresh: bool = False) -> int:
        """The truth at a recorded step (0 without a record); ``fresh``: the node's skill started
        afresh, perceiving correctly, instead of the running one with its latched targets."""
        return 0 if record is None else int(self._rollout(record, fresh=fresh))

    def _rollout(self, record: tuple, *, fresh: bool, budget: int | None = None, hand_path: list | None = None) -> bool:
        """``plan_fails`` from a recorded step (``budget``: the truth's by default); the world is
        left as it was."""
        state, skill, node = record
        current = self._world.save()
        self._world.load(state)
        try:
            return plan_fails(self._world, None if fresh else skill, node, budget or self._budget, hand_path)
        finally:
            self._world.load(current)

    def visible(self, values: np.ndarray, hands: np.ndarray) -> np.ndarray:
        """``values`` (``refined()``) from the first step at which the frames can show the failure:
        in each run of 1s, the first step at which a fresh start of the current node (perceiving
        correctly, the benchmark's counterfactual in the loop) cannot complete the task either (a
        jam, a slip, a lost object: at once; bisected, a run taken as absorbing) or, if earlier, at
        which the hand (``hands`` [T, 3], the recorded positions) is ``DIVERGENCE_M`` from where
        that fresh start, from the run's first step, takes it (a latched wrong target: the hand
        heads beside the object, pushes on without it). A run with neither stays 0."""
        values = np.asarray(values, np.int32)
        visible = np.zeros_like(values)
        edges = np.flatnonzero(np.diff(np.r_[0, values, 0]))
        for start, end in zip(edges[0::2], edges[1::2]):
            steps = [t for t in range(start, end) if self._records[t] is not None]
            if not steps:
                continue
            onsets = [self._diverges(steps[0], end, hands)]
            if self._evaluate(self._records[steps[-1]], fresh=True):
                low, high = -1, len(steps) - 1      # steps[high] fails afresh; steps[low] does not (or none)
                while high - low > 1:
                    mid = (low + high) // 2
                    if self._evaluate(self._records[steps[mid]], fresh=True):
                        high = mid
                    else:
                        low = mid
                onsets.append(steps[high])
            onsets = [onset for onset in onsets if onset is not None]
            if onsets:
                visible[min(onsets):end] = 1
        return visible

    def _diverges(self, start: int, end: int, hands: np.ndarray) -> int | None:
        """First step in [start, end) at which the recorded hand is ``DIVERGENCE_M`` from the fresh
        start's (from ``start``; None: never, or the fresh roll-out ended first)."""
        path: list[np.ndarray] = []
        self._rollout(self._records[start], fresh=True, budget=end - start, hand_path=path)
        if not path:
            return None
        gaps = np.linalg.norm(np.asarray(hands[start:start + len(path)]) - np.asarray(path), axis=1)
        far = np.flatnonzero(gaps >= DIVERGENCE_M)
        return int(start + far[0]) if far.size else None

    def refined(self) -> np.ndarray:
        values = list(self.values)
        done = [i for i, evaluated in enumerate(self._evaluated) if evaluated]
        for a, b in zip(done, done[1:]):
            if values[a] == values[b] or any(r is None for r in self._records[a:b]):
                continue
            low, high = a, b            # values[low] differs from values[b], values[high] == values[b]
            while high - low > 1:
                mid = (low + high) // 2
                if self._evaluate(self._records[mid]) == values[b]:
                    high = mid
                else:
                    low = mid
            values[a + 1:b] = [values[a]] * (high - a - 1) + [values[b]] * (b - high)
        return np.asarray(values, np.int32)


# --------------------------------------------------------------------------------------------
# Trials
# --------------------------------------------------------------------------------------------


class Monitor(Protocol):
    """`rmjax.orchestrator.monitors.InProcessMonitor` / `HTTPMonitor`."""

    def reset(self, instruction: str) -> None: ...

    def step(self, frames) -> graph_lib.Prediction: ...


class SilentMonitor:
    """A monitor that never reports anything (no phase of the graph, p_fail and p_comp 0): the
    graph moves on only by its skills' time-outs, holding every finished skill for
    ``TaskGraph.skill_timeout_steps`` as a monitored graph does while its monitor confirms nothing
    (the chain corpus's 'silent' row)."""

    def reset(self, instruction: str) -> None:
        return None

    def step(self, frames) -> graph_lib.Prediction:
        return graph_lib.Prediction(schema.PHASES[0], 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class TrialSetup:
    """One trial: task, index, seed, failure type (its plan is drawn from the seed)."""

    task: str
    index: int
    seed: int
    failure_type: str

    @property
    def trial_id(self) -> str:
        return f"{self.task}/{self.index:02d}"


def plan_trials(tasks: tuple[str, ...], trials_per_task: int, seed: int = 0) -> list[TrialSetup]:
    """Trials of each task cycle through 'none' and the task's failure types (fixed seeds)."""
    setups = []
    for task_index, name in enumerate(tasks):
        kinds = ("none",) + get_task(name).failures
        for index in range(trials_per_task):
            trial_seed = int(np.random.SeedSequence([seed, task_index, index]).generate_state(1)[0])
            setups.append(TrialSetup(name, index, trial_seed, kinds[index % len(kinds)]))
    return setups


@dataclasses.dataclass
class Trial:
    """What one trial did (per control step arrays have length ``steps``)."""

    setup: TrialSetup
    row: str
    steps: int
    truth: np.ndarray                 # [T] 0/1 ground truth (module docstring)
    sim_phase: np.ndarray             # [T] int, the simulator's phase
    predictions: list[graph_lib.Prediction | None]
    skills: list[str]                 # [T] skill run at each step
    events: list[graph_lib.Event]
    success: bool
    fault_onset: int | None           # control step the fault started (None: never)
    outcome: str                      # done / aborted / budget
    seconds: float
    film: list[np.ndarray] = dataclasses.field(default_factory=list)
    # [T] the frame change the alarm was given (None where withheld: the skill held the arm on
    # purpose, or a first frame; graph.Orchestrator), monitored rows only
    frame_changes_seen: list[float | None] = dataclasses.field(default_factory=list)
    # [T] |xyz| of the skill's command behind each step's frame (the previous step's; None at 0)
    commanded: list[float | None] = dataclasses.field(default_factory=list)
    declared_complete: bool = False   # the monitor's completion rule ended it (graph.Orchestrator)
    # [T] the simulator's success flag at each step (what a completion rule should declare)
    completed: list[bool] = dataclasses.field(default_factory=list)
    recording: "Recording | None" = None   # what the cameras saw and the robot did (run_trial(record=))

    @property
    def alarms(self) -> list[int]:
        return [event.step for event in self.events if event.kind == "alarm"]


@dataclasses.dataclass
class Recording:
    """A trial as a robot log: per control step t the cameras' frames and the robot state at t,
    the command sent after them (noise included, as the arm received it; zeros after the last
    step, when the orchestrator stopped) and Meta-World's reward after it."""

    frames: dict[str, list[np.ndarray]]   # camera -> [T] uint8 [h, w, 3]
    states: list[np.ndarray]              # [T] float32 [4]: hand xyz, gripper opening
    visible_truth: np.ndarray | None      # [T] 0/1 the truth the frames can show (_Truth.visible)
    commands: list[np.ndarray]            # [T] float32 [4]: dx, dy, dz, grip
    rewards: list[float]                  # [T]
    action_repeat: int                    # simulator steps per control step


def chain_episode(trial: Trial, episode_id: str, post_success_steps: int | None = None) -> schema.Episode:
    """A recorded trial (``run_trial(record=True)``) as a labelled episode of the benchmark's
    schema: phase = the simulator's phase rules, failure = the trial's ground truth where the
    frames can show it (``Recording.visible_truth``: the plan needs a recovery that a fresh,
    correctly perceiving start of the skill would need too, the benchmark's counterfactual in
    the loop), completion = 1 from the first step the simulator reports success. What a monitor
    in the loop sees, labelled as a monitor can know it. ``post_success_steps``: the episode ends
    this many steps after the first success, as the benchmark's do (None: the whole trial; an
    open-loop chain runs its last skill on to its time-out, pressing on a pressed button)."""
    recording = trial.recording
    if recording is None:
        raise ValueError(f"trial {trial.setup.trial_id} ({trial.row}) was not recorded: run_trial(record=True)")
    task = get_task(trial.setup.task)
    completion = np.maximum.accumulate(np.asarray(trial.completed, np.int32))
    steps = trial.steps
    if post_success_steps is not None and completion.any():
        steps = min(steps, int(np.argmax(completion)) + post_success_steps + 1)
    return schema.Episode(
        episode_id=episode_id, task=task.name, instruction=task.instruction,
        images={camera: np.stack(frames[:steps]) for camera, frames in recording.frames.items()},
        state=np.stack(recording.states[:steps]).astype(np.float32),
        action=np.stack(recording.commands[:steps]).astype(np.float32),
        reward=np.asarray(recording.rewards[:steps], np.float32), seed=trial.setup.seed,
        failure_type=trial.setup.failure_type, action_repeat=recording.action_repeat, success=trial.success,
        phase=np.asarray(trial.sim_phase[:steps], np.int32),
        failure=np.asarray(recording.visible_truth[:steps], np.int32), completion=completion[:steps],
        label_mask=np.ones(steps, bool), timestamps=np.arange(steps) * recording.action_repeat * SIM_DT)


def _seeds(setup: TrialSetup, layout_attempt: int) -> tuple[int, int, int]:
    layout = np.random.SeedSequence([setup.seed, 0, layout_attempt]).generate_state(1)[0]
    plan, noise = np.random.SeedSequence([setup.seed, 1]).generate_state(2)
    return int(layout), int(plan), int(noise)


def nominal_layout(world: World, setup: TrialSetup) -> int:
    """First layout seed (of ``LAYOUT_ATTEMPTS``) on which the nominal chain succeeds unfaulted
    (remembered by the world, so rows replaying the trial do not search again)."""
    if setup.seed in world.layouts:
        return world.layouts[setup.seed]
    budget = world.task.max_steps // world.action_repeat
    for attempt in range(LAYOUT_ATTEMPTS):
        layout, _, _ = _seeds(setup, attempt)
        world.reset(layout, RecoverableFaults(faults_lib.FaultPlan(), 0))
        if not plan_fails(world, None, 0, budget):
            break
    else:
        logging.warning("trial %s: the nominal skill chain fails on %d layouts; using the last", setup.trial_id,
                        LAYOUT_ATTEMPTS)
    world.layouts[setup.seed] = layout
    return layout


def run_trial(world: World, setup: TrialSetup, row: str, monitor: Monitor | None = None,
              alarm: graph_lib.Alarm | None = None, *, film: bool = False, truth_stride: int = 3,
              max_steps: int | None = None, completion: tuple[float, int] | None = None,
              fresh_window_on_resume: bool = False, still_min_command: float = 0.0,
              completion_alarm: bool = False, rearm_when_cleared: bool = False, rearm_hold_steps: int = 0,
              record: bool = False) -> Trial:
    """Plays one trial (module docstring).

    Args:
      world: a `World` of ``setup.task`` (with the monitor's cameras when ``monitor`` is given).
      setup: the trial.
      row: 'open_loop' (no monitor), 'oracle' (the simulator's truth as the monitor),
        'oracle_hold' (the oracle that never confirms the completion: module docstring) or any
        other name with ``monitor`` given.
      monitor: the monitor client (rows other than ``SIMULATOR_ROWS``).
      alarm: a fresh alarm rule (rows other than open_loop).
      film: keep one film frame per step.
      truth_stride: the ground truth is evaluated every this many control steps and at every
        skill start (the oracle sees it so), changes are bisected afterwards (`_Truth`).
      max_steps: stop after this many control steps (default: ``BUDGET_FACTOR`` x the task's
        step budget).
      completion: (p_comp threshold, steps in a row) that declare the task done in the monitor
        rows (the run's calibrated completion rule); None: the task graph's own.
      fresh_window_on_resume: when the graph resumes after a recovery, the monitor starts a new
        window (``monitor.reset``): it no longer sees the recovery's frames, which no episode it
        was trained on holds.
      still_min_command: the orchestrator's motion gate in the monitor rows
        (``graph.TaskGraph.still_min_command``; the point's ``stillness.min_command``).
      completion_alarm: the graph's last time-out is an alarm, not DONE
        (``graph.TaskGraph.alarm_unconfirmed_completion``; a monitor row that acts on alarms).
      rearm_when_cleared: after a recovery the alarm re-arms only once it has cleared, never
        after the graph's ``rearm_steps`` (``graph.TaskGraph.rearm_steps=None``; the monitor rows).
      rearm_hold_steps: after a recovery the alarm stays disarmed this many steps of the resumed
        graph (``graph.TaskGraph.rearm_hold_steps``; the monitor rows).
      record: keep the cameras' frames, robot states and commands (``Trial.recording``; the
        world needs cameras): ``chain_episode`` turns the trial into a labelled episode.
    """
    if record and not world.cameras:
        raise ValueError(f"trial {setup.trial_id}: record=True needs a World with cameras")
    start_time = time.perf_counter()
    task, graph = world.task, skills.GRAPHS[setup.task]
    if row not in SIMULATOR_ROWS:
        graph = dataclasses.replace(graph, still_min_command=float(still_min_command),
                                    alarm_unconfirmed_completion=bool(completion_alarm),
                                    rearm_steps=None if rearm_when_cleared else graph.rearm_steps,
                                    rearm_hold_steps=int(rearm_hold_steps))
        if completion is not None:
            graph = dataclasses.replace(graph, completion_threshold=float(completion[0]),
                                        completion_steps=int(completion[1]))
    if world.task.name != setup.task:
        raise ValueError(f"trial {setup.trial_id} needs a world of {setup.task!r}, got {world.task.name!r}")
    layout = nominal_layout(world, setup)
    _, plan_seed, noise_seed = _seeds(setup, 0)
    plan = trial_fault(setup.failure_type, task, np.random.default_rng(plan_seed))
    world.reset(layout, RecoverableFaults(plan, noise_seed))
    orchestrator = graph_lib.Orchestrator(graph, None if row == "open_loop" else alarm)
    if row not in SIMULATOR_ROWS:
        if monitor is None:
            raise ValueError(f"row {row!r} needs a monitor")
        monitor.reset(task.instruction)
    skill = _start(skills.make_skill(task.name, orchestrator.skill), world)
    epoch = orchestrator.epoch
    budget = int(BUDGET_FACTOR * task.max_steps) // world.action_repeat if max_steps is None else max_steps
    truth = _Truth(world, truth_stride)
    phases, predictions, ran, frames, commanded, completed = [], [], [], [], [], []
    fault_onset, restarted = None, True
    command = None          # |xyz| of the command behind the current frame (None before the first)
    recording = Recording({camera: [] for camera in world.cameras}, [], None, [], [], world.action_repeat) \
        if record else None
    for step in range(budget):
        failed = truth.observe(step, skill, orchestrator.node, orchestrator.mode == graph_lib.RECOVER, restarted)
        restarted = False
        phase = world.phase()
        phases.append(phase)
        completed.append(bool(world.success))
        if fault_onset is None and world.faults.onset is not None and world.faults.onset <= world.sim_step:
            fault_onset = step
        if film:
            frames.append(world.film_frame())
        step_frames = world.frames() if (record or row not in SIMULATOR_ROWS) else None
        if recording is not None:
            for camera, frame in step_frames.items():
                recording.frames[camera].append(frame)
            recording.states.append(world.obs[:4].astype(np.float32))
        if row == "open_loop":
            prediction = None
        elif row in ORACLE_ROWS:
            confirmed = completed[-1] and row == "oracle"
            prediction = graph_lib.Prediction(schema.PHASES[phase], float(failed), float(confirmed))
        else:
            prediction = monitor.step(step_frames)
        predictions.append(prediction)
        commanded.append(command)
        orchestrator.update(step, prediction, skill.finished(world.obs), command)
        if orchestrator.finished:
            ran.append(orchestrator.skill)
            break
        if orchestrator.epoch != epoch:
            epoch, restarted = orchestrator.epoch, True
            if fresh_window_on_resume and monitor is not None and orchestrator.events[-1].kind == "resume":
                monitor.reset(task.instruction)
            if orchestrator.mode == graph_lib.RECOVER:
                world.faults.recovered()
            skill = _start(skills.make_skill(task.name, orchestrator.skill), world)
        ran.append(orchestrator.skill)
        action = skill.action(world.obs)
        command = float(np.linalg.norm(action[:3]))
        world.step(action)
        if recording is not None:
            recording.commands.append(world.recent[-1].astype(np.float32))
            recording.rewards.append(world.reward)
    if recording is not None and len(recording.commands) < len(recording.states):   # stopped: no command
        recording.commands.append(np.zeros(4, np.float32))
        recording.rewards.append(world.reward)
    outcome = orchestrator.mode if orchestrator.finished else "budget"
    success = bool(world.success)
    values = truth.refined()
    if recording is not None:
        recording.visible_truth = truth.visible(values, np.asarray(recording.states)[:, :3])
    return Trial(setup, row, len(values), values, np.asarray(phases, np.int32), predictions,
                 ran, list(orchestrator.events), success, fault_onset, outcome,
                 time.perf_counter() - start_time, frames, list(orchestrator.frame_changes_seen), commanded,
                 orchestrator.declared_complete, completed, recording)
