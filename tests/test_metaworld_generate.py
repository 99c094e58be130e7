"""Tests of the Meta-World benchmark generator: labels, failures, rendering, determinism, RLDS.

Label checks run roll-outs without images (cheap); rendering and RLDS writing use 32 px
images and a handful of episodes. Budget: ~2 minutes on 2 cores.
"""

import collections
import json
import os
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from data_pipelines.metaworld import generate, labels, render, rollout  # noqa: E402
from data_pipelines.metaworld.tasks import (MONITOR_TASKS, PRETRAIN_TASKS,  # noqa: E402
                                            UNSEEN_MONITOR_TASKS, get_task)
from rmjax.data import schema  # noqa: E402
from rmjax.data.fingerprint import load_fingerprint  # noqa: E402

# Measured agreement of state-derived phases with the expert's branches on nominal runs is
# ~0.92 (README.md); the test bound leaves room for layout variation.
AGREEMENT_BOUND = 0.8
CAMERAS = ("corner", "corner4", "behindGripper")
# The scripted experts' P-controllers warn on every clipped action.
pytestmark = pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high")


@pytest.fixture(scope="module")
def task_envs():
    envs = {}

    def get(name):
        if name not in envs:
            envs[name] = rollout.TaskEnv(get_task(name))
        return envs[name]

    return get


def _episode(task_envs, task, failure="none", seed=7, repeat=2, rig=None):
    spec = rollout.EpisodeSpec(f"{task}-{failure}-{seed}", task, seed, failure_type=failure,
                               action_repeat=repeat, labelled=True, post_success_steps=4)
    return rollout.run_episode(spec, task_envs(task), rig)


def _first_appearances(phases):
    order = []
    for p in phases:
        name = schema.PHASES[int(p)]
        if name not in order:
            order.append(name)
    return order


def test_corpus_membership():
    assert len(PRETRAIN_TASKS) >= 10
    assert set(UNSEEN_MONITOR_TASKS) == {"push", "button-press-topdown"}
    assert {"pick-place", "peg-insert-side"} <= set(PRETRAIN_TASKS)
    structures = {get_task(t).phases for t in MONITOR_TASKS}
    assert len(structures) == 4  # four different phase structures


def test_nominal_episodes_follow_documented_phase_order(task_envs):
    agree = total = 0
    for task in MONITOR_TASKS:
        spec = get_task(task)
        episode, info = _episode(task_envs, task)
        assert episode.success, task
        # completion: 0 ... 0 1 ... 1, ending in 1; failure never set on a success.
        completion = episode.completion
        assert completion[0] == 0 and completion[-1] == 1, task
        assert np.all(np.diff(completion) >= 0), task
        assert not episode.failure.any(), task
        assert episode.label_mask.all()
        # Phases: only the task's own, first seen in the documented order, ending in the last.
        order = _first_appearances(episode.phase)
        assert set(order) <= set(spec.phases), (task, order)
        assert order == [p for p in spec.phases if p in order], (task, order)
        assert schema.PHASES[episode.phase[-1]] == spec.phases[-1], task
        assert len(order) >= len(spec.phases) - 1, (task, order)
        agree += int(np.sum(info["expert_phase"] == episode.phase))
        total += episode.num_steps
        # Robot-only state: hand xyz + gripper opening; actions in [-1, 1].
        assert episode.state.shape == (episode.num_steps, rollout.STATE_DIM)
        assert np.abs(episode.action).max() <= 1.0
    assert agree / total > AGREEMENT_BOUND, agree / total


@pytest.mark.parametrize("task,failure", [
    ("pick-place", "drop"), ("pick-place", "missed_grasp"), ("pick-place", "arm_stall"),
    ("push", "action_noise"), ("pick-place", "knocked_away"),
])
def test_failure_is_labelled_at_a_sensible_step(task_envs, task, failure):
    episode, info = _episode(task_envs, task, failure, repeat=3)
    k = episode.action_repeat
    assert not episode.success and not episode.completion.any()
    failing = np.flatnonzero(episode.failure)
    assert failing.size, "a failed episode must carry failure labels"
    onset = failing[0]
    assert np.all(episode.failure[onset:] == 1), "failure stays 1 once set"
    assert 0 < onset < episode.num_steps
    if failure in ("drop", "arm_stall", "knocked_away"):
        # The counterfactual onset is the step the fault takes effect (+- one control step).
        fault_step = info["fault_onset"] / k
        assert abs(onset - fault_step) <= 2, (onset, fault_step)
    if failure == "drop":
        # Dropped mid-transport: the object was lifted before (phase transport reached).
        assert schema.PHASE_TO_INDEX["transport"] in episode.phase[:onset + 1]
    if failure == "missed_grasp":
        # Lost once the gripper closes off target (the expert never reopens it): it was
        # commanded closed by then and has started to close.
        assert episode.action[:onset + 1, 3].max() > 0.5
        assert episode.state[onset, 3] < episode.state[0, 3] - 0.02, episode.state[onset]
    if failure == "action_noise":
        assert onset >= 2


def test_transient_fault_recovers_without_failure_labels(task_envs):
    episode, info = _episode(task_envs, "pick-place", "transient", seed=11)
    assert episode.success and episode.completion[-1] == 1
    assert not episode.failure.any()


def test_failure_search_matches_linear_scan():
    calls = []

    def failed(t):
        calls.append(t)
        return t >= 37

    assert labels.first_failing_index(failed, 100) == 37
    assert len(calls) <= 9
    assert labels.first_failing_index(lambda t: False, 50) is None
    np.testing.assert_array_equal(labels.failure_labels(3, 5), [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(labels.completion_labels([0, 0, 1, 0, 1]), [0, 0, 1, 1, 1])


def test_progress_ignores_short_flicker():
    spec = get_task("pick-place")
    reach, pick = schema.PHASE_TO_INDEX["reach"], schema.PHASE_TO_INDEX["pick"]
    flicker = [reach] * 8 + [pick] * 2 + [reach] * 8
    assert labels.progress_ranks(spec, np.array(flicker)).max() == 0
    held = [reach] * 8 + [pick] * (labels.REGRESSION_STEPS + 1)
    assert labels.progress_ranks(spec, np.array(held))[-1] == 1
    transport = labels.recovery_rank(spec)
    assert spec.phases[transport] == "transport"
    assert labels.regressed(spec, np.array([reach] * labels.REGRESSION_STEPS), transport)
    assert not labels.regressed(spec, np.array([reach] * (labels.REGRESSION_STEPS - 1)), transport)
    # Re-aligning before the grasp is approach, not recovery.
    assert not labels.regressed(spec, np.array([reach] * 20), 1)


def test_images_are_upright(task_envs):
    task_env = task_envs("pick-place")
    task_env.reset(3)
    rig = render.CameraRig(task_env.model, task_env.data, CAMERAS, 48)
    try:
        images = rig.render()
        segmentation = rig.render_segmentation()
        raw = render.CameraRig(task_env.model, task_env.data, ("corner",), 48)
        try:
            raw._renderer.update_scene(task_env.data, camera="corner")
            np.testing.assert_array_equal(images["corner"], raw._renderer.render()[::-1, ::-1])
        finally:
            raw.close()
    finally:
        rig.close()
    model = task_env.model
    pads = {model.geom("leftpad_geom").id, model.geom("rightpad_geom").id}
    puck = model.geom("objGeom").id
    for camera in CAMERAS:
        assert images[camera].shape == (48, 48, 3) and images[camera].dtype == np.uint8
        rows = np.arange(48)[:, None].repeat(48, 1)
        seg = segmentation[camera]
        pad_rows, puck_rows = rows[np.isin(seg, list(pads))], rows[seg == puck]
        assert pad_rows.size and puck_rows.size, camera
        # At reset the gripper hangs ~18 cm above the puck: upright, it is higher in the image.
        assert pad_rows.mean() < puck_rows.mean(), camera


def test_same_seed_gives_identical_arrays(task_envs):
    task_env = task_envs("push")
    rig = render.CameraRig(task_env.model, task_env.data, ("corner", "behindGripper"), 32)
    try:
        spec = rollout.EpisodeSpec("push-det", "push", 5, failure_type="arm_stall",
                                   action_repeat=3, labelled=True, post_success_steps=2,
                                   post_failure_steps=6)
        first, _ = rollout.run_episode(spec, task_env, rig)
        _episode(task_envs, "push", "none", seed=9, repeat=3)   # disturb the env in between
        second, _ = rollout.run_episode(spec, task_env, rig)
    finally:
        rig.close()
    for field in ("state", "action", "reward", "phase", "failure", "completion"):
        np.testing.assert_array_equal(getattr(first, field), getattr(second, field), field)
    for camera in first.images:
        np.testing.assert_array_equal(first.images[camera], second.images[camera], camera)
    assert first.images["corner"].std() > 0
    other, _ = rollout.run_episode(rollout.EpisodeSpec("push-other", "push", 6, action_repeat=3,
                                                       labelled=True), task_env)
    assert not np.array_equal(other.state[:5], first.state[:5])  # other seed, other layout


def test_plans_are_nested_and_sized_like_the_paper():
    plans = generate.plan_corpora("paper", seed=0)
    train = plans["monitor"]["train"]
    assert len(train) == 100 and len(plans["test"]["test"]) == 66
    assert len({s.task for s in plans["pretrain"]["train"]}) >= 10
    assert not {s.task for s in plans["pretrain"]["train"]} & set(UNSEEN_MONITOR_TASKS)
    budgets = generate.label_budgets(generate.PRESETS["paper"].budgets, train)
    assert len(budgets["13"]) == 52 and set(budgets["13"]) <= set(budgets["25"])
    test_types = {s.failure_type for s in plans["test"]["test"]}
    assert test_types == set(schema.FAILURE_TYPES)
    assert {s.action_repeat for s in plans["test"]["test"]} == {1, 2, 3}
    validation = plans["monitor"]["validation"]  # calibrates the alarm: failures and nominal runs
    assert len(validation) == 40
    for task in {s.task for s in train}:
        kinds = collections.Counter(s.failure_type for s in validation if s.task == task)
        assert set(kinds) - {"none", "transient"} == set(get_task(task).failures), (task, kinds)
        assert (kinds["none"], kinds["transient"], sum(kinds.values())) == (4, 1, 10), (task, kinds)
    small = [s for s in train if s.episode_id in budgets["13"]]
    assert {s.failure_type for s in small} - {"none"}, "the small budget holds failures too"
    held_out = plans["calibration"][generate.CALIBRATION_SPLIT]  # the conformal threshold's nominal runs
    for task in MONITOR_TASKS:
        kinds = collections.Counter(s.failure_type for s in held_out if s.task == task)
        assert kinds == {"none": 15, "transient": 5}, (task, kinds)
    assert {s.action_repeat for s in held_out} == {1, 2, 3}
    assert not {s.seed for s in held_out} & {s.seed for c in ("monitor", "test") for v in plans[c].values() for s in v}
    ids = [s.episode_id for c in plans.values() for v in c.values() for s in v]
    assert len(ids) == len(set(ids))
    assert generate.plan_corpora("paper", seed=0) == plans
    reseeded = generate.plan_corpora("paper", seed=1)
    assert reseeded["test"]["test"][0].seed != plans["test"]["test"][0].seed


def test_demo_plan_gives_every_task_its_failure_types_to_learn_and_to_be_tested_on():
    """./demo.sh's preset: 12 labelled episodes per task (half nominal) whose failures cover
    each task's types except at most one, nominal and failure runs in validation (the alarm's
    calibration) and a test set of 24 with every failure type (no transient faults)."""
    plans = generate.plan_corpora("demo", seed=0)
    train, validation, test = plans["monitor"]["train"], plans["monitor"]["validation"], plans["test"]["test"]
    assert (len(train), len(validation), len(test)) == (48, 24, 24)
    assert set(generate.label_budgets(generate.PRESETS["demo"].budgets, train)["6"]) <= {s.episode_id for s in train}
    for task in MONITOR_TASKS:
        kinds = collections.Counter(s.failure_type for s in train if s.task == task)
        assert kinds["none"] == 6 and len(set(get_task(task).failures) - set(kinds)) <= 1, (task, kinds)
        checks = collections.Counter(s.failure_type for s in validation if s.task == task)
        assert checks["none"] == 2 and sum(checks.values()) - checks["none"] - checks["transient"] == 3, (task, checks)
    assert {s.failure_type for s in test} == set(schema.FAILURE_TYPES) - {"transient"}
    assert sum(s.failure_type == "none" for s in test) == 12
    assert not any(plans["calibration"].values()), "the demo keeps its figures: no calibration corpus"


def test_reduced_tiny_corpus_is_readable_rlds(tmp_path):
    tfds = pytest.importorskip("tensorflow_datasets")
    full = generate.plan_corpora("tiny", seed=0)
    plans = {
        "pretrain": {"train": full["pretrain"]["train"][2:4]},
        "monitor": {"train": [s for s in full["monitor"]["train"] if s.task == "push"],
                    "validation": full["monitor"]["validation"][-1:]},
        "test": {"test": [s for s in full["test"]["test"]
                          if s.task == "button-press-topdown"][:2]},
    }
    report = generate.generate_corpus(str(tmp_path), "tiny", image_size=32, cameras=CAMERAS,
                                      workers=1, plans=plans)
    assert report["frames"] > 0 and report["steps_per_second"] > 0
    with open(tmp_path / generate.REPORT_FILE) as f:
        assert json.load(f)["datasets"].keys() == {"pretrain", "monitor", "test"}
    for corpus, path in report["datasets"].items():  # each corpus's digests, as its writer stored them
        assert report["fingerprints"][corpus] == load_fingerprint(path)["digest"]
    # A later build of the calibration corpus into the same directory adds to the report; one
    # of another build (image size) is refused before simulating anything.
    calibration = {"calibration": {generate.CALIBRATION_SPLIT: full["calibration"][generate.CALIBRATION_SPLIT][:1]}}
    added = generate.generate_corpus(str(tmp_path), "tiny", image_size=32, cameras=CAMERAS, workers=1,
                                     corpora=("calibration",), plans=calibration)
    assert added["datasets"].keys() == {"pretrain", "monitor", "test", "calibration"}
    assert added["episodes"]["monitor"] == report["episodes"]["monitor"] and added["corpora_built"] == ["calibration"]
    with open(tmp_path / generate.REPORT_FILE) as f:
        assert json.load(f) == added
    with pytest.raises(ValueError, match="image_size: 32 there, 48 here"):
        generate.generate_corpus(str(tmp_path), "tiny", image_size=48, cameras=CAMERAS, workers=1,
                                 corpora=("calibration",), plans=calibration)
    held_out = tfds.builder_from_directory(added["datasets"]["calibration"])
    assert set(held_out.info.splits) == {generate.CALIBRATION_SPLIT}

    pretrain = tfds.builder_from_directory(report["datasets"]["pretrain"])
    episode = next(iter(tfds.as_numpy(pretrain.as_dataset(split="train"))))
    steps = list(episode["steps"])
    assert "phase" not in steps[0] and "failure" not in steps[0], "pre-training stores no labels"
    assert steps[0]["observation"]["image_corner"].shape == (32, 32, 3)
    assert steps[0]["observation"]["state"].shape == (rollout.STATE_DIM,)
    assert steps[0]["is_first"] and steps[-1]["is_last"]

    monitor_dir = report["datasets"]["monitor"]
    monitor = tfds.builder_from_directory(monitor_dir)
    assert set(monitor.info.splits) == {"train", "validation"}
    with open(os.path.join(monitor_dir, "label_budgets.json")) as f:
        manifest = json.load(f)
    assert set(manifest["budgets"]["1"]) <= set(manifest["budgets"]["2"])
    assert os.path.exists(os.path.join(monitor_dir, schema.STATISTICS_FILE))
    test = tfds.builder_from_directory(report["datasets"]["test"])
    for ep in tfds.as_numpy(test.as_dataset(split="test")):
        steps = list(ep["steps"])
        phase = np.array([s["phase"] for s in steps])
        failure = np.array([s["failure"] for s in steps])
        completion = np.array([s["completion"] for s in steps])
        button = get_task("button-press-topdown")
        assert set(phase) <= {schema.PHASE_TO_INDEX[p] for p in button.phases}
        assert np.all(np.diff(failure) >= 0) and np.all(np.diff(completion) >= 0)
        assert ep["episode_metadata"]["success"] == bool(completion[-1])
        assert steps[0]["language_instruction"].decode() == button.instruction


def test_the_chain_plan_plays_every_kind_in_both_rows_on_seeds_of_its_own():
    """The chain corpus (built on request): per task every kind ('none' and the task's failure
    types) in turn, open loop then oracle (and silent or oracle_hold when asked: their episodes
    keep the hold after success); nested budgets; seeds distinct from every other corpus's and from Table II's
    trials (launch.closed_loop --seed 0-2)."""
    from data_pipelines.metaworld import closed_loop

    plans = generate.plan_corpora("paper", seed=0)
    train, validation = plans["chain"]["train"], plans["chain"]["validation"]
    assert (len(train), len(validation)) == (200, 40) and "chain" not in generate.DEFAULT_CORPORA
    for task in MONITOR_TASKS:
        kinds = ("none",) + get_task(task).failures
        first = [(s.failure_type, s.row) for s in train if s.task == task][:len(generate.DEFAULT_CHAIN_ROWS) * len(kinds)]
        assert set(first) == {(kind, row) for kind in kinds for row in generate.DEFAULT_CHAIN_ROWS}, task
        assert all(s.action_repeat == 2 for s in train if s.task == task)
    three = generate.plan_corpora("paper", seed=0, chain_rows=("open_loop", "oracle", "silent"))["chain"]["train"]
    assert {(s.row, s.post_success_steps) for s in three} == {("open_loop", 8), ("oracle", 8), ("silent", 16)}
    assert [s.seed for s in three] == [s.seed for s in train]
    # the oracle_hold row in the oracle's place: the same kinds on the same seeds, the hold kept
    held = generate.plan_corpora("paper", seed=0, chain_rows=("open_loop", "oracle_hold"))["chain"]["train"]
    assert [(s.seed, s.failure_type) for s in held] == [(s.seed, s.failure_type) for s in train]
    assert [(s.row, s.post_success_steps) for s in held] == [
        ("oracle_hold", 16) if s.row == "oracle" else (s.row, 8) for s in train]
    with pytest.raises(ValueError, match="need distinct names from"):
        generate.plan_corpora("paper", chain_rows=("open_loop", "rmjax"))
    budgets = generate.label_budgets(generate.PRESETS["paper"].chain_budgets, train)
    assert [len(budgets[n]) for n in ("13", "25", "50")] == [52, 100, 200]
    assert set(budgets["13"]) <= set(budgets["25"]) <= set(budgets["50"])
    table2 = {setup.seed for seed in range(3) for setup in closed_loop.plan_trials(MONITOR_TASKS, 40, seed)}
    others = {s.seed for c in ("monitor", "test", "calibration") for v in plans[c].values() for s in v}
    chain = {s.seed for s in train + validation}
    assert len(chain) == 240 and not chain & (table2 | others)
    with pytest.raises(ValueError, match="does not apply to task 'push'"):
        generate.ChainSpec("x", "push", 0, 1, "drop", "open_loop")
    with pytest.raises(ValueError, match="row 'rmjax' not in"):
        generate.ChainSpec("x", "push", 0, 1, "none", "rmjax")


def test_chain_episodes_are_written_with_the_loop_labels(tmp_path):
    """Two chain episodes (a drop played open loop, its oracle twin that recovers) written as
    RLDS: the failure label is the loop's truth where the frames show it (1 from the slip on,
    open loop; back to 0 after the oracle's recovery), completion the simulator's success,
    budgets nested."""
    tfds = pytest.importorskip("tensorflow_datasets")
    spec = dict(task="pick-place", index=2, seed=11, failure_type="drop", action_repeat=2)
    open_loop = generate.ChainSpec("pick-place-chain-002-open_loop", row="open_loop", **spec)
    oracle = generate.ChainSpec("pick-place-chain-003-oracle", row="oracle", **spec)
    report = generate.generate_corpus(str(tmp_path), "tiny", image_size=32, cameras=("corner4", "behindGripper"),
                                      workers=1, corpora=("chain",),
                                      plans={"chain": {"train": [open_loop, oracle], "validation": [
                                          generate.ChainSpec("pick-place-chain_validation-000-open_loop", "pick-place",
                                                             0, 12, "none", "open_loop")]}})
    assert report["episodes"]["chain"]["episodes"] == 3
    path = report["datasets"]["chain"]
    with open(os.path.join(path, "label_budgets.json")) as f:
        assert json.load(f)["budgets"] == {"1": [open_loop.episode_id], "2": [open_loop.episode_id,
                                                                               oracle.episode_id]}
    assert "rows open_loop, oracle" in tfds.builder_from_directory(path).info.description
    episodes = {ep["episode_metadata"]["episode_id"].decode(): ep
                for ep in tfds.as_numpy(tfds.builder_from_directory(path).as_dataset(split="train"))}
    labels = {name: {key: np.array([s[key] for s in ep["steps"]]) for key in ("failure", "completion", "phase")}
              for name, ep in episodes.items()}
    played, recovered = labels[open_loop.episode_id], labels[oracle.episode_id]
    assert not episodes[open_loop.episode_id]["episode_metadata"]["success"] and played["failure"][-1] == 1
    assert np.all(np.diff(played["failure"]) >= 0) and played["completion"].max() == 0
    assert episodes[oracle.episode_id]["episode_metadata"]["success"] and recovered["completion"][-1] == 1
    assert recovered["failure"].max() == 1 and recovered["failure"][-1] == 0, "the recovery clears the truth"
    assert set(recovered["phase"]) <= {schema.PHASE_TO_INDEX[p] for p in get_task("pick-place").phases}
    # an episode ends at most post_success_steps (8) after the first success, as the benchmark's
    nominal = next(iter(tfds.as_numpy(tfds.builder_from_directory(path).as_dataset(split="validation"))))
    completion = np.array([s["completion"] for s in nominal["steps"]])
    assert completion[-1] == 1 and len(completion) - int(np.argmax(completion)) <= 9


# A build whose worker process is killed mid-way (the out-of-memory killer, a crash in MuJoCo's
# renderer): it must stop with an error naming what happened, not wait forever for the episode.
_KILLED_WORKER_BUILD = textwrap.dedent("""
    import multiprocessing, os, signal
    from data_pipelines.metaworld import generate

    update = generate._Progress.update

    def kill_a_worker_after_the_first_episode(self, *args):
        update(self, *args)
        if self.bar.n == 1:
            os.kill(multiprocessing.active_children()[0].pid, signal.SIGKILL)

    generate._Progress.update = kill_a_worker_after_the_first_episode
    plans = generate.plan_corpora("tiny", 0)
    try:
        generate.generate_corpus("unused", "tiny", image_size=32, workers=2, corpora=("test",),
                                 write=False, plans={"test": {"test": plans["test"]["test"][:4]}})
    except RuntimeError as error:
        print("ERROR:", error)
""")


def test_a_killed_worker_stops_the_build_with_an_error():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run([sys.executable, "-c", _KILLED_WORKER_BUILD], cwd=root, capture_output=True,
                          text=True, timeout=180, env={**os.environ, "OMP_NUM_THREADS": "1"})
    # (the other worker's episode, in flight at the kill, may finish first: 1 or 2 done)
    assert re.search(r"ERROR: an episode worker died after [12] of 4 episodes", done.stdout), \
        done.stdout + done.stderr[-3000:]
    assert "corpus 'test'" in done.stdout
