"""Simulating one Meta-World episode: expert + faults + rendering + labels.

`TaskEnv` wraps one environment and its scripted expert in one process (layouts drawn from a
seed, snapshot/restore of the full MuJoCo state). `run_episode(spec, task_env, rig)` plays an
`EpisodeSpec` and returns a `schema.Episode` plus diagnostics. Control rate: with
`action_repeat` k the expert is queried every k simulator steps, its command is held for k
steps, and every k-th state is recorded (k = 1, 2, 3 -> 80, 40, 26.7 Hz). The recorded states
are saved as MuJoCo snapshots and rendered after the labels are known, so a failed episode
is cut `post_failure_steps` after its failure onset without rendering the rest.

Robot state stored per step (robot-only, so a monitor cannot read the object pose):
`[hand x, hand y, hand z, gripper opening]` (obs[0:4]). Action: the expert's commanded
`[dx, dy, dz, grip]` in [-1, 1] (what the policy asked for; an actuator fault such as a frozen
arm is not visible in it).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from rmjax.data import schema
from data_pipelines.metaworld import faults as faults_lib
from data_pipelines.metaworld import labels as labels_lib
from data_pipelines.metaworld.tasks import TaskSpec, get_task

STATE_DIM = 4
ACTION_DIM = 4
SIM_DT = 0.0125  # seconds per Meta-World step (frame_skip 5 x 2.5 ms)


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """Everything that determines one episode (the arrays are a pure function of it).

    Attributes:
      episode_id: unique id within its dataset.
      task: `tasks.TASKS` key.
      seed: drives the object/goal layout, the fault parameters and the noise.
      failure_type: one of `schema.FAILURE_TYPES`.
      action_repeat: control-rate divisor k in {1, 2, 3}.
      labelled: compute phase/failure/completion (monitor tasks only).
      max_steps: simulator-step budget (default: the task's).
      post_success_steps: recorded steps kept after the first success.
      post_failure_steps: recorded steps kept after the failure onset (labelled episodes).
    """

    episode_id: str
    task: str
    seed: int
    failure_type: str = "none"
    action_repeat: int = 1
    labelled: bool = False
    max_steps: int | None = None
    post_success_steps: int = 8
    post_failure_steps: int = 24

    def __post_init__(self):
        spec = get_task(self.task)
        if self.failure_type not in schema.FAILURE_TYPES:
            raise ValueError(f"episode {self.episode_id}: failure_type {self.failure_type!r} "
                             f"not in {schema.FAILURE_TYPES}")
        if self.action_repeat not in (1, 2, 3):
            raise ValueError(f"episode {self.episode_id}: action_repeat {self.action_repeat} "
                             "not in (1, 2, 3)")
        if self.labelled and not spec.labelled:
            raise ValueError(f"episode {self.episode_id}: task {self.task!r} has no phase rules")
        allowed = (("none", "transient") + spec.failures if spec.labelled
                   else ("none", "action_noise"))
        if self.failure_type not in allowed:
            raise ValueError(f"episode {self.episode_id}: failure {self.failure_type!r} does not "
                             f"apply to task {self.task!r} (allowed: {allowed})")


@dataclasses.dataclass
class _Snapshot:
    physics: np.ndarray
    prev_obs: np.ndarray
    path_length: int
    obs: np.ndarray
    success: bool


class TaskEnv:
    """One Meta-World environment with its scripted expert (one per task per process)."""

    def __init__(self, task: TaskSpec):
        # Optional heavy dependencies (the [sim] extra), imported once MUJOCO_GL is set.
        import mujoco
        from metaworld import _env_dict, policies

        self._mujoco = mujoco
        self.task = task
        self.env = _env_dict.ALL_V3_ENVIRONMENTS[task.env_name]()
        self.policy = getattr(policies, task.policy)()
        task_kwargs = _env_dict.ML1_ARGS_KWARGS[task.env_name]["kwargs"]
        self._task_kwargs = {k: v for k, v in task_kwargs.items() if k != "task_id"}
        self._state_spec = (mujoco.mjtState.mjSTATE_INTEGRATION
                            | mujoco.mjtState.mjSTATE_WARMSTART)
        self._state_size = mujoco.mj_stateSize(self.model, self._state_spec)
        self._object_geom = (None if task.object_geom is None
                             else self.model.geom(task.object_geom).id)
        self._pad_geoms = tuple(self.model.geom(name).id
                                for name in ("leftpad_geom", "rightpad_geom"))
        self.obj_init = np.zeros(3)
        self.obs = None
        self.success = False

    @property
    def model(self):
        return self.env.model

    @property
    def data(self):
        return self.env.data

    def reset(self, layout_seed: int) -> np.ndarray:
        """Draws the object/goal layout from `layout_seed` (as `metaworld.MT1` does, without
        building 50 tasks) and resets; returns the [39] observation."""
        env = self.env
        env._set_task_called = True
        if env._partially_observable:
            env._partially_observable = False
            del env.sawyer_observation_space  # cached_property, recomputed with the goal
        env._set_task_inner(**self._task_kwargs)
        env.seed(int(layout_seed))
        env._freeze_rand_vec, env.seeded_rand_vec = False, True
        self._mujoco.mj_resetData(env.model, env.data)
        env.reset()                          # samples a valid layout (tasks resample inside)
        env._freeze_rand_vec = True          # ... and keeps it for the real reset
        self._mujoco.mj_resetData(env.model, env.data)
        obs, _ = env.reset()
        self.obs, self.success = obs, False
        self.obj_init = obs[4:7].copy()
        return obs

    def step(self, action: np.ndarray) -> float:
        obs, reward, _, _, info = self.env.step(action)
        self.obs, self.success = obs, bool(info["success"])
        return float(reward)

    def snapshot(self) -> _Snapshot:
        physics = np.empty(self._state_size)
        self._mujoco.mj_getState(self.model, self.data, physics, self._state_spec)
        return _Snapshot(physics, self.env._prev_obs.copy(), self.env.curr_path_length,
                         self.obs.copy(), self.success)

    def restore(self, snap: _Snapshot) -> None:
        self._mujoco.mj_setState(self.model, self.data, snap.physics, self._state_spec)
        self._mujoco.mj_forward(self.model, self.data)
        env = self.env
        for site in env._target_site_config:
            env._set_pos_site(*site)
        env._prev_obs = snap.prev_obs.copy()
        env.curr_path_length = snap.path_length
        env._did_see_sim_exception = False
        self.obs, self.success = snap.obs.copy(), snap.success

    def _pads_touch_object(self) -> bool:
        """Both finger pads press on the object (Meta-World's `touching_object`, vectorised)."""
        contact = self.data.contact
        if self._object_geom is None or len(contact.geom) == 0:
            return False
        geoms = contact.geom
        force = self.data.efc_force[contact.efc_address]
        with_object = np.any(geoms == self._object_geom, axis=1)
        return all(force[with_object & np.any(geoms == pad, axis=1)].sum() > 0
                   for pad in self._pad_geoms)

    def features(self) -> labels_lib.SimFeatures:
        obs = self.obs
        pads = self._pads_touch_object()
        return labels_lib.SimFeatures(
            tcp=self.env.tcp_center.copy(), gripper=float(obs[3]), obj=obs[4:7].copy(),
            obj_init=self.obj_init, goal=obs[36:39].copy(), pads_contact=bool(pads),
            success=self.success)

    def knock(self, velocity: tuple[float, float, float]) -> None:
        """Sets the object's linear velocity (m/s, world frame)."""
        model, mujoco = self.model, self._mujoco
        body = model.geom_bodyid[self._object_geom]
        joint = model.body_jntadr[body]
        if joint < 0 or model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"task {self.task.name}: object {self.task.object_geom!r} has no free "
                             "joint, it cannot be knocked away")
        dof = model.jnt_dofadr[joint]
        self.data.qvel[dof:dof + 3] = velocity

    @property
    def free_object(self) -> bool:
        if self._object_geom is None:
            return False
        joint = self.model.body_jntadr[self.model.geom_bodyid[self._object_geom]]
        return joint >= 0 and self.model.jnt_type[joint] == self._mujoco.mjtJoint.mjJNT_FREE

    def hand_object_distance(self) -> float:
        return float(np.linalg.norm(self.env.tcp_center - self.obs[4:7]))

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(self.policy.get_action(obs), np.float64)


MAX_ATTEMPTS = 4


def _seeds(seed: int, attempt: int = 0, layout_attempt: int = 0) -> tuple[int, int, int]:
    """(layout, fault plan, noise) seeds of an episode."""
    layout = np.random.SeedSequence([seed, 0, layout_attempt]).generate_state(1)[0]
    plan, noise = np.random.SeedSequence([seed, 1, attempt]).generate_state(2)
    return int(layout), int(plan), int(noise)


def _fault_plan(spec: EpisodeSpec, task_env: "TaskEnv", attempt: int) -> faults_lib.FaultPlan:
    task = task_env.task
    if not task.labelled:  # pre-training tasks: nominal or mildly noisy policy roll-outs
        sigma = 0.3 if spec.failure_type == "action_noise" else 0.0
        return faults_lib.FaultPlan(spec.failure_type, noise_sigma=sigma)
    _, plan_seed, _ = _seeds(spec.seed, attempt)
    return faults_lib.draw_fault_plan(spec.failure_type, task.phases,
                                      np.random.default_rng(plan_seed), attempt=attempt,
                                      free_object=task_env.free_object)


def _wanted(failure_type: str, success: bool) -> bool:
    """Whether an outcome fits the episode's intent (failures fail, transients recover)."""
    if failure_type == "none":
        return True
    return success if failure_type == "transient" else not success


def _counterfactual_failed(task_env: TaskEnv, snap: _Snapshot, window, sim_step: int,
                           budget: int, progress: int, action_repeat: int) -> bool:
    """Clean expert from `snap` (actuator fault `window` kept): True if it cannot succeed
    within `budget` simulator steps without regressing below `progress`."""
    task = task_env.task
    task_env.restore(snap)
    if task_env.success:
        return False
    recent = []
    for step in range(budget):
        if step % action_repeat == 0:
            command = np.clip(task_env.expert_action(task_env.obs), -1.0, 1.0)
        executed = command if window is None else window.apply(command, sim_step + step)
        task_env.step(executed)
        if task_env.success:
            return False
        recent = (recent + [labels_lib.state_phase(task, task_env.features())])[
            -labels_lib.REGRESSION_STEPS:]
        if labels_lib.regressed(task, np.asarray(recent), progress):
            return True
    return True


def run_episode(spec: EpisodeSpec, task_env: TaskEnv, rig=None) -> tuple[schema.Episode, dict]:
    """Plays one episode; returns the `schema.Episode` and diagnostics.

    Monitor tasks first draw a layout on which the clean expert succeeds at this control rate
    (peg-insert-side fails on some layouts at action repeat 2); then an injected failure that
    happens not to make the episode fail (or a transient fault the expert does not recover
    from) is redrawn. Both use cheap roll-outs without images or labels (up to MAX_ATTEMPTS
    each); the chosen layout and plan are then played with rendering and labels.

    Args:
      spec: what to play.
      task_env: a `TaskEnv` for `spec.task`.
      rig: a `render.CameraRig` on `task_env`'s model, or None for no images (labels only).

    Returns:
      (episode, info) with info keys 'expert_phase' ([T] int32, the mirrored expert branch on
      the clean observation; labelled episodes only), 'sim_steps', 'counterfactual_calls',
      'fault_onset' (simulator step at which the fault started, or the knock; None if never),
      'attempts', 'layout_attempts', 'seconds'.
    """
    start = time.perf_counter()
    probe = dataclasses.replace(spec, labelled=False)
    layout_attempt = 0
    if task_env.task.labelled:
        for layout_attempt in range(MAX_ATTEMPTS):
            trial, _ = _play(probe, task_env, None, faults_lib.FaultPlan(), 0, layout_attempt)
            if trial.success:
                break
    attempt = 0
    if spec.failure_type != "none":
        for attempt in range(MAX_ATTEMPTS):
            plan = _fault_plan(spec, task_env, attempt)
            trial, _ = _play(probe, task_env, None, plan, attempt, layout_attempt)
            if _wanted(spec.failure_type, trial.success):
                break
    plan = _fault_plan(spec, task_env, attempt)
    episode, info = _play(spec, task_env, rig, plan, attempt, layout_attempt)
    info["attempts"] = attempt + 1
    info["layout_attempts"] = layout_attempt + 1
    info["seconds"] = time.perf_counter() - start
    logging.debug("episode %s: %d steps, success=%s, %.2fs", spec.episode_id, episode.num_steps,
                  episode.success, info["seconds"])
    return episode, info


def _play(spec: EpisodeSpec, task_env: TaskEnv, rig, plan: faults_lib.FaultPlan,
          attempt: int, layout_attempt: int) -> tuple[schema.Episode, dict]:
    task = task_env.task
    layout_seed, _, noise_seed = _seeds(spec.seed, attempt, layout_attempt)
    injector = faults_lib.FaultInjector(plan, noise_seed)
    k = spec.action_repeat
    max_steps = spec.max_steps or task.max_steps
    task_env.reset(layout_seed)

    states, actions, rewards, snaps, sim_index = [], [], [], [], []
    sim_phases, sim_success, expert_phases = [], [], []
    labelled = spec.labelled

    def note_state():
        if task.labelled:  # phases also arm the fault triggers
            phase = labels_lib.state_phase(task, task_env.features())
            sim_phases.append(phase)
            injector.observe(len(sim_success), schema.PHASES[phase])
        sim_success.append(task_env.success)

    note_state()
    sim_step, success_record = 0, None
    while sim_step < max_steps:
        if success_record is not None and len(actions) - success_record >= spec.post_success_steps:
            break
        if labelled or rig is not None:
            snaps.append(task_env.snapshot())
        if labelled:
            expert_phases.append(labels_lib.expert_phase(task, task_env.obs, task_env.success))
        obs = task_env.obs
        command = injector.policy_action(task_env.expert_action(injector.policy_obs(obs)), sim_step)
        states.append(obs[:STATE_DIM].astype(np.float32))
        actions.append(command)
        sim_index.append(sim_step)
        reward = 0.0
        for _ in range(k):
            distance = task_env.hand_object_distance() if task.object_geom else np.inf
            if injector.knock_due(distance, sim_step):
                task_env.knock(plan.knock_velocity)
            reward = task_env.step(injector.actuator_action(command, sim_step))
            sim_step += 1
            note_state()
        rewards.append(reward)
        if success_record is None and any(sim_success[sim_index[-1]:sim_step + 1]):
            success_record = len(actions)  # the next recorded state is past the success

    num_steps = len(actions)
    sim_index = np.asarray(sim_index)
    succeeded = bool(np.any(sim_success))
    info = {"sim_steps": sim_step, "counterfactual_calls": 0,
            "fault_onset": injector.knocked_at if plan.knock_distance > 0 else injector.onset}
    labels = {}
    keep = num_steps
    if labelled:
        phases = np.asarray(sim_phases, np.int32)
        progress = labels_lib.progress_ranks(task, phases)
        window = injector.actuator_window()
        calls = [0]

        def failed(index: int) -> bool:
            calls[0] += 1
            s = int(sim_index[index])
            active = window if (window is not None and window.start <= s) else None
            return _counterfactual_failed(task_env, snaps[index], active, s, max_steps - s,
                                          int(progress[s]), k)

        first = None if succeeded else labels_lib.first_failing_index(failed, num_steps)
        if first is not None:
            keep = min(num_steps, first + spec.post_failure_steps)
        # A success between two recorded states counts from the next recorded one.
        success_upto = np.maximum.accumulate(np.asarray(sim_success))[sim_index]
        labels = dict(phase=phases[sim_index][:keep],
                      failure=labels_lib.failure_labels(first, num_steps)[:keep],
                      completion=labels_lib.completion_labels(success_upto)[:keep],
                      label_mask=np.ones(keep, bool))
        info["expert_phase"] = np.asarray(expert_phases, np.int32)[:keep]
        info["counterfactual_calls"] = calls[0]
    images: dict[str, list[np.ndarray]] = {}
    for snap in snaps[:keep] if rig is not None else ():
        task_env.restore(snap)
        for camera, image in rig.render().items():
            images.setdefault(camera, []).append(image)
    episode = schema.Episode(
        episode_id=spec.episode_id, task=task.name, instruction=task.instruction,
        images={c: np.stack(v) for c, v in images.items()},
        state=np.stack(states[:keep]), action=np.stack(actions[:keep]).astype(np.float32),
        reward=np.asarray(rewards[:keep], np.float32), seed=spec.seed,
        failure_type=spec.failure_type, action_repeat=k, success=succeeded,
        timestamps=sim_index[:keep] * SIM_DT, **labels)
    return episode, info
