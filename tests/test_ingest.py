"""Ingest: users' recordings (videos + npz + interval annotations) and foreign RLDS layouts."""

import json
import os

import cv2
import numpy as np
import pytest
import tensorflow_datasets as tfds

from data_pipelines.ingest import recordings
from data_pipelines.ingest.annotations import labels_from_annotations
from data_pipelines.ingest.dataset_specs import load_dataset_spec, suggest_spec
from data_pipelines.rlds_writer import write_tfds
from data_pipelines.synthetic import make_synthetic_episodes
from rmjax.data import schema
from rmjax.data.config import DataConfig
from rmjax.data.pipeline import make_pretrain_iterator, make_sft_iterator
from rmjax.data.validation import EpisodeError

CAMERAS = ("front", "wrist")
STEP_DT = 0.1  # robot log at 10 Hz; videos at 20 fps


def _intervals(episode, times):
    """Per-step labels -> the interval JSON a user would write (boundaries halfway between steps)."""
    edges = np.concatenate([[0.0], (times[1:] + times[:-1]) / 2, [times[-1]]])
    phases, start = [], 0
    for i in range(1, episode.num_steps + 1):
        if i == episode.num_steps or episode.phase[i] != episode.phase[start]:
            phases.append({"start": edges[start], "end": edges[i], "label": schema.PHASES[episode.phase[start]]})
            start = i
    failed = np.flatnonzero(episode.failure)
    completed = np.flatnonzero(episode.completion)
    return {"phases": phases,
            "failures": [{"start": edges[failed[0]]}] if len(failed) else [],
            "completion": edges[completed[0]] if len(completed) else None}


def _write_recording(root, episode, *, with_meta):
    episode_dir = os.path.join(root, episode.episode_id)
    os.makedirs(episode_dir)
    times = np.arange(episode.num_steps) * STEP_DT
    for camera in CAMERAS:
        writer = cv2.VideoWriter(os.path.join(episode_dir, f"{camera}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 20,
                                 (32, 32))
        for frame in episode.images[camera]:
            big = cv2.cvtColor(np.repeat(np.repeat(frame, 2, 0), 2, 1), cv2.COLOR_RGB2BGR)
            writer.write(big)
            writer.write(big)  # two video frames per robot step
        writer.release()
    np.savez(os.path.join(episode_dir, "trajectory.npz"), state=episode.state, action=episode.action,
             timestamps=1000.0 + times)  # any clock origin
    with open(os.path.join(episode_dir, "annotations.json"), "w") as f:
        json.dump(_intervals(episode, times), f)
    if with_meta:
        with open(os.path.join(episode_dir, "meta.json"), "w") as f:
            json.dump({"instruction": "stack the blocks", "task": "stack", "success": episode.success}, f)


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    root = tmp_path_factory.mktemp("recordings")
    episodes = make_synthetic_episodes(3, T=12, cameras=CAMERAS, image_size=16, seed=4)
    for index, episode in enumerate(episodes):
        _write_recording(str(root / "src"), episode, with_meta=index == 0)
    path = recordings.main(["--src", str(root / "src"), "--out", str(root / "out"), "--name", "user_robot",
                            "--image-size", "16", "--instruction", "put the square on the goal",
                            "--val-fraction", "0.3"])
    return path, episodes


def test_recordings_become_labelled_rlds(ingested):
    path, episodes = ingested
    builder = tfds.builder_from_directory(path)
    assert {s: builder.info.splits[s].num_examples for s in builder.info.splits} == {"train": 2, "val": 1}
    read = list(tfds.as_numpy(builder.as_dataset(split="train"))) + list(tfds.as_numpy(builder.as_dataset(split="val")))
    for example, episode in zip(read, episodes):
        steps = list(example["steps"])
        assert example["episode_metadata"]["episode_id"].decode() == episode.episode_id
        for key in ("phase", "failure", "completion"):  # interval annotations -> the original per-step labels
            np.testing.assert_array_equal([s[key] for s in steps], getattr(episode, key))
        assert all(s["label_mask"] for s in steps)
        np.testing.assert_array_equal(np.stack([s["observation"]["state"] for s in steps]), episode.state)
        for camera in CAMERAS:  # MJPG is lossy: frames match on average, step-aligned
            frames = np.stack([s["observation"][schema.image_key(camera)] for s in steps]).astype(np.float32)
            assert np.abs(frames - episode.images[camera]).mean() < 8.0
    instructions = [list(e["steps"])[0]["language_instruction"].decode() for e in read]
    assert instructions == ["stack the blocks", "put the square on the goal", "put the square on the goal"]
    batch = next(make_sft_iterator(DataConfig(path, cameras=CAMERAS, image_size=16, window=4, context_delta=2,
                                              batch_size=2)))
    assert batch["frames"].shape == (2, 6, 2, 16, 16, 3)


def test_annotation_errors_name_the_interval():
    times = np.arange(5) * 0.5
    good = {"phases": [{"start": 0, "end": 1.0, "label": "reach"}, {"start": 1.0, "end": 2.0, "label": "pick"}],
            "failures": [{"start": 1.5, "end": 1.9}], "completion": None}
    labels = labels_from_annotations(good, times, "ep")
    np.testing.assert_array_equal(labels["phase"], [1, 1, 2, 2, 2])
    np.testing.assert_array_equal(labels["failure"], [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(labels["label_mask"], [True] * 5)
    bad_label = {"phases": [good["phases"][0], {"start": 1.0, "end": 2.0, "label": "grasp"}]}
    with pytest.raises(EpisodeError, match=r"annotations.phases\[1\].label.*'grasp'"):
        labels_from_annotations(bad_label, times, "ep")
    overlapping = {"phases": [good["phases"][0], {"start": 0.5, "end": 2.0, "label": "pick"}]}
    with pytest.raises(EpisodeError, match="overlaps"):
        labels_from_annotations(overlapping, times, "ep")
    gap = labels_from_annotations({"phases": [good["phases"][1]]}, times, "ep")
    np.testing.assert_array_equal(gap["label_mask"], [False, False, True, True, True])


def test_short_video_and_missing_camera_are_named(ingested, tmp_path):
    path, episodes = ingested
    episode = episodes[0]
    _write_recording(str(tmp_path), episode, with_meta=True)
    episode_dir = os.path.join(tmp_path, episode.episode_id)
    short = dict(np.load(os.path.join(episode_dir, "trajectory.npz")))
    short["timestamps"] = short["timestamps"] * 3  # the robot log outlasts the videos
    np.savez(os.path.join(episode_dir, "trajectory.npz"), **short)
    with pytest.raises(EpisodeError, match=r"front.avi.*video ends"):
        recordings.load_recording(episode_dir, cameras=CAMERAS, image_size=16)
    with pytest.raises(EpisodeError, match=r"image_top.*no video"):
        recordings.load_recording(episode_dir, cameras=("top",), image_size=16)



def test_cameras_are_the_union_over_episodes_and_a_missing_one_is_named(tmp_path):
    """The first episode lacks the wrist video: an error naming both, or that episode skipped."""
    episodes = make_synthetic_episodes(3, T=6, cameras=CAMERAS, image_size=16, seed=5)
    for episode in episodes:
        _write_recording(str(tmp_path / "src"), episode, with_meta=False)
    first = sorted(e.episode_id for e in episodes)[0]
    os.remove(tmp_path / "src" / first / "wrist.avi")
    with pytest.raises(EpisodeError, match=rf"episode '{first}', field 'steps/observation/image_wrist'.*\['wrist'\]"):
        recordings.ingest(str(tmp_path / "src"), str(tmp_path / "out"), name="partial", image_size=16,
                          instruction="stack")
    assert not (tmp_path / "out").exists()  # checked before anything is decoded or written

    path = recordings.main(["--src", str(tmp_path / "src"), "--out", str(tmp_path / "out"), "--name", "partial",
                            "--image-size", "16", "--instruction", "stack", "--skip-bad-episodes"])
    builder = tfds.builder_from_directory(path)
    assert builder.info.splits["train"].num_examples == 2
    assert {schema.image_key(c) for c in CAMERAS} <= set(builder.info.features["steps"]["observation"])
    with open(os.path.join(path, recordings.REPORT_FILE)) as f:
        report = json.load(f)
    assert report["cameras"] == list(CAMERAS)
    assert report["episodes"] == sorted(e.episode_id for e in episodes)[1:]
    assert [os.path.basename(s["directory"]) for s in report["skipped"]] == [first]
    assert "image_wrist" in report["skipped"][0]["error"]

def test_foreign_rlds_through_a_dataset_spec(tmp_path):
    rng = np.random.default_rng(0)
    features = tfds.features.FeaturesDict({"steps": tfds.features.Dataset({
        "observation": {"image": tfds.features.Image(shape=(24, 24, 3)),
                        "proprio": tfds.features.Tensor(shape=(5,), dtype=np.float32),
                        "natural_language_instruction": tfds.features.Text()},
        "action": tfds.features.Tensor(shape=(3,), dtype=np.float32),
    })})
    episodes = []
    for index in range(3):
        num_steps = 9 + index
        episodes.append({"steps": {"observation": {
            "image": rng.integers(0, 256, (num_steps, 24, 24, 3), dtype=np.uint8),
            "proprio": rng.normal(size=(num_steps, 5)).astype(np.float32),
            "natural_language_instruction": ["open the drawer"] * num_steps},
            "action": rng.normal(size=(num_steps, 3)).astype(np.float32)}})
    path = write_tfds(str(tmp_path), "foreign_robot", features,
                      {"train": ((str(i), e) for i, e in enumerate(episodes))})
    spec = suggest_spec(path)
    assert spec.image_keys == {"image": "steps/observation/image"}
    assert (spec.state_key, spec.instruction_key) == ("steps/observation/proprio",
                                                      "steps/observation/natural_language_instruction")
    spec = load_dataset_spec({"image_keys": {"front": "steps/observation/image"},
                              "state_key": "steps/observation/proprio", "action_key": "steps/action",
                              "instruction_key": "steps/observation/natural_language_instruction",
                              "episode_id_key": None, "task_key": None})
    iterator = make_pretrain_iterator(DataConfig(path, spec=spec, image_size=16, context_delta=2, tau_max=3,
                                                 batch_size=4, shuffle=False))
    batch = next(iterator)
    assert iterator.table.episode_ids == ["train_000000", "train_000001", "train_000002"]
    assert batch["context_images"].shape == (4, 2, 1, 16, 16, 3)
    states = np.concatenate([e["steps"]["observation"]["proprio"] for e in episodes]).astype(np.float64)
    first = episodes[0]["steps"]["observation"]["proprio"]
    expected = (first[batch["time"]] - states.mean(0)) / states.std(0)  # statistics from the scan
    np.testing.assert_allclose(batch["state"], expected, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="unknown fields"):
        load_dataset_spec({"image_keys": {"front": "x"}, "camera": "front"})
