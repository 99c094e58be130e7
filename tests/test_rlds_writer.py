"""The RLDS writer: exact round trip through plain tfds, splits, statistics, validation."""

import json
import os

import numpy as np
import pytest
import tensorflow_datasets as tfds

from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from rmjax.data import schema
from rmjax.data.validation import EpisodeError

CAMERAS = ("front", "wrist")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    train = make_synthetic_episodes(3, T=(9, 13), cameras=CAMERAS, image_size=16, seed=1)
    val = make_synthetic_episodes(2, T=(9, 13), cameras=CAMERAS, image_size=16, seed=2)
    path = write_synthetic_dataset(tmp_path_factory.mktemp("rlds"), splits={"train": train, "val": val},
                                   cameras=CAMERAS, image_size=16)
    return path, {"train": train, "val": val}


def _read_split(path, split):
    builder = tfds.builder_from_directory(path)
    episodes = []
    for example in tfds.as_numpy(builder.as_dataset(split=split)):
        steps = list(example["steps"])
        stacked = {key: np.stack([s[key] for s in steps]) for key in steps[0] if key != "observation"}
        stacked["observation"] = {k: np.stack([s["observation"][k] for s in steps]) for k in steps[0]["observation"]}
        episodes.append((example["episode_metadata"], stacked))
    return episodes


def test_round_trip_is_exact_through_plain_tfds(written):
    path, splits = written
    for split, expected in splits.items():
        read = _read_split(path, split)
        assert len(read) == len(expected)
        for (metadata, steps), episode in zip(read, expected):
            assert metadata["episode_id"].decode() == episode.episode_id
            assert metadata["task"].decode() == episode.task
            assert metadata["failure_type"].decode() == episode.failure_type
            assert int(metadata["action_repeat"]) == episode.action_repeat
            assert bool(metadata["success"]) == episode.success
            assert int(metadata["seed"]) == episode.seed
            for camera in CAMERAS:  # PNG is lossless
                np.testing.assert_array_equal(steps["observation"][schema.image_key(camera)], episode.images[camera])
            np.testing.assert_array_equal(steps["observation"]["state"], episode.state)
            np.testing.assert_array_equal(steps["action"], episode.action)
            for key in ("phase", "failure", "completion", "label_mask"):
                np.testing.assert_array_equal(steps[key], getattr(episode, key))
            num_steps = episode.num_steps
            assert steps["is_first"].tolist() == [True] + [False] * (num_steps - 1)
            assert steps["is_last"].tolist() == [False] * (num_steps - 1) + [True]
            assert steps["is_terminal"].tolist() == [False] * (num_steps - 1) + [episode.success]
            assert set(steps["language_instruction"].tolist()) == {episode.instruction.encode()}


def test_statistics_match_numpy_over_train_split(written):
    path, splits = written
    with open(os.path.join(path, schema.STATISTICS_FILE)) as f:
        stats = json.load(f)
    state = np.concatenate([e.state for e in splits["train"]]).astype(np.float64)
    action = np.concatenate([e.action for e in splits["train"]]).astype(np.float64)
    for key, values in (("state", state), ("action", action)):
        np.testing.assert_allclose(stats[key]["mean"], values.mean(0), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(stats[key]["std"], values.std(0), rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(stats[key]["min"], values.min(0))
        np.testing.assert_array_equal(stats[key]["max"], values.max(0))
    assert stats["splits"] == ["train"]
    assert stats["num_steps"] == len(state)
    assert stats["num_episodes_per_split"] == {"train": 3, "val": 2}


def test_unlabelled_dataset_stores_no_labels_and_refuses_to_overwrite(tmp_path):
    episodes = make_synthetic_episodes(1, T=6, cameras=("front",), image_size=8, labelled=False)
    path = write_synthetic_dataset(tmp_path, episodes, cameras=("front",), image_size=8, labelled=False,
                                   image_encoding="jpeg")
    steps = tfds.builder_from_directory(path).info.features["steps"]
    assert not set(schema.LABEL_KEYS + (schema.LABEL_MASK_KEY,)) & set(steps.keys())
    with pytest.raises(FileExistsError, match="overwrite"):
        write_synthetic_dataset(tmp_path, episodes, cameras=("front",), image_size=8, labelled=False)


def test_duplicate_ids_and_missing_labels_are_refused(tmp_path):
    episodes = make_synthetic_episodes(2, T=6, cameras=("front",), image_size=8, seed=3)
    episodes[1].episode_id = episodes[0].episode_id
    with pytest.raises(EpisodeError, match="duplicate"):
        write_synthetic_dataset(tmp_path / "a", episodes, cameras=("front",), image_size=8)
    unlabelled = make_synthetic_episodes(1, T=6, cameras=("front",), image_size=8, labelled=False)
    with pytest.raises(EpisodeError, match=r"synthetic_0_0000.*steps/phase.*missing"):
        write_synthetic_dataset(tmp_path / "b", unlabelled, cameras=("front",), image_size=8, labelled=True)
