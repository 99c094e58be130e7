"""Bad input: every defect gets an error naming the episode and field, or is skipped and counted."""

import dataclasses
import glob
import os
import shutil

import numpy as np
import pytest
import tensorflow as tf

from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset, write_unchecked_dataset
from rmjax.data.budgets import write_budget_manifest
from rmjax.data.config import DataConfig
from rmjax.data.index import INDEX_DIR
from rmjax.data.pipeline import make_eval_iterator, make_pretrain_iterator, make_sft_iterator
from rmjax.data.reader import EpisodeSource
from rmjax.data.records import example_layout
from rmjax.data.validation import EpisodeError, validate_episode

CAMERAS = ("front",)
SIZE = 16
LAYOUT = dict(cameras=CAMERAS, image_size=SIZE, state_dim=8, action_dim=4, labelled=True)


def _episode(seed=0, T=8):
    return make_synthetic_episodes(1, T=T, cameras=CAMERAS, image_size=SIZE, seed=seed, id_prefix=f"bad{seed}")[0]


def _nan_state(e):
    e.state[3, 1] = np.nan


def _inf_action(e):
    e.action[5, 0] = np.inf


def _bad_phase(e):
    e.phase[2] = 9


def _empty_instruction(e):
    e.instruction = "  "


def _wrong_size(e):
    e.images["front"] = np.zeros((e.num_steps, SIZE // 2, SIZE // 2, 3), np.uint8)


def _missing_camera(e):
    e.images = {"top": e.images["front"]}


# defect -> (mutation, field named in the error, words in the error)
DEFECTS = {
    "nan_state": (_nan_state, "steps/observation/state", "non-finite.*step 3"),
    "inf_action": (_inf_action, "steps/action", "non-finite.*step 5"),
    "bad_phase": (_bad_phase, "steps/phase", "label 9 at step 2 is outside"),
    "empty_instruction": (_empty_instruction, "steps/language_instruction", "is empty"),
    "wrong_size": (_wrong_size, "steps/observation/image_front", r"shape \(8, 8, 8, 3\)"),
    "missing_camera": (_missing_camera, "steps/observation", r"missing \['front'\]"),
}


@pytest.mark.parametrize("defect", sorted(DEFECTS))
def test_writer_validation_names_episode_and_field(defect):
    mutate, field, words = DEFECTS[defect]
    episode = _episode()
    mutate(episode)
    with pytest.raises(EpisodeError, match=words) as info:
        validate_episode(episode, **LAYOUT)
    assert info.value.episode_id == episode.episode_id and info.value.field == field
    assert episode.episode_id in str(info.value) and field in str(info.value)


def test_writer_refuses_a_short_episode():
    with pytest.raises(EpisodeError, match="1 steps, fewer than the 4"):
        validate_episode(_episode(T=1), **LAYOUT, min_steps=4)


# Defects a reader meets in data it did not write (the writer would refuse them): each is one
# episode of a dataset written without checks; `image_size=None` lets a wrong-size frame in.
READ_DEFECTS = {
    "nan_state": ("steps/observation/state", "non-finite"),
    "inf_action": ("steps/action", "non-finite"),
    "bad_phase": ("steps/phase", "outside"),
    "empty_instruction": ("steps/language_instruction", "is empty"),
    "wrong_size": ("steps/observation/image_front", "image at step 4 is 8x8, expected 16x16"),
    "short": ("steps", "3 steps, fewer than the 4"),
}


@pytest.fixture(scope="module")
def bad_dataset(tmp_path_factory):
    episodes = [_episode(seed=0), _episode(seed=1)]
    for seed, defect in enumerate(sorted(READ_DEFECTS), start=2):
        episode = _episode(seed=seed, T=3 if defect == "short" else 8)
        if defect == "wrong_size":  # one small frame inside the episode
            frames = list(episode.images["front"])
            frames[4] = frames[4][: SIZE // 2, : SIZE // 2]
            episode.images["front"] = frames
        elif defect != "short":
            DEFECTS[defect][0](episode)
        episode.episode_id = defect
        episodes.append(episode)
    path = write_unchecked_dataset(tmp_path_factory.mktemp("bad"), episodes, cameras=CAMERAS, image_size=None)
    write_budget_manifest(path, {defect: [defect] for defect in READ_DEFECTS})
    return path


def _config(path, **overrides):
    return dataclasses.replace(DataConfig(path, cameras=CAMERAS, image_size=SIZE, window=4, context_delta=1,
                                          batch_size=2), **overrides)


def test_reader_skips_and_counts_every_bad_episode(bad_dataset):
    iterator = make_sft_iterator(_config(bad_dataset, skip_bad_episodes=True))
    assert iterator.table.episode_ids == ["bad0_0_0000", "bad1_1_0000"]
    skipped = {episode: (field, problem) for episode, field, problem in iterator.report.skipped}
    assert sorted(skipped) == sorted(READ_DEFECTS)
    for defect, (field, words) in READ_DEFECTS.items():
        assert skipped[defect][0] == field and words in skipped[defect][1], (defect, skipped[defect])
    assert "6 skipped" in iterator.report.summary()
    next(iterator)  # the good episodes still stream


@pytest.mark.parametrize("defect", sorted(READ_DEFECTS))
def test_reader_raises_naming_episode_and_field(bad_dataset, defect):
    field, words = READ_DEFECTS[defect]
    with pytest.raises(EpisodeError, match=words) as info:
        make_sft_iterator(_config(bad_dataset, label_budget=defect))  # the budget selects the one episode
    assert (info.value.episode_id, info.value.field) == (defect, field)


def test_missing_camera_in_dataset_names_the_key(bad_dataset):
    with pytest.raises(KeyError, match="image_top"):
        make_pretrain_iterator(_config(bad_dataset, cameras=("front", "top")))


def _corrupted_copy(src, dst, damage, *, keep_index=True):
    shutil.copytree(src, dst)
    if not keep_index:
        shutil.rmtree(os.path.join(dst, INDEX_DIR))
    (record_file,) = glob.glob(os.path.join(dst, "*-train.tfrecord-*"))
    with open(record_file, "r+b") as f:
        damage(f, os.path.getsize(record_file))
    return str(dst)


def _flip_byte(f, position):
    f.seek(position)
    byte = f.read(1)
    f.seek(position)
    f.write(bytes([byte[0] ^ 0xFF]))


@pytest.fixture(scope="module")
def clean_dataset(tmp_path_factory):
    episodes = make_synthetic_episodes(3, T=8, cameras=CAMERAS, image_size=SIZE, seed=9)
    return write_synthetic_dataset(tmp_path_factory.mktemp("clean"), episodes, cameras=CAMERAS, image_size=SIZE)


@pytest.mark.parametrize("index", ["verified", "absent"])
@pytest.mark.parametrize("damage, words, lost", [
    (lambda f, size: _flip_byte(f, size // 2), "corrupt record", 1),
    (lambda f, size: f.truncate(size - 100), "truncated record", 1),
])
def test_corrupt_and_truncated_records(clean_dataset, tmp_path, damage, words, lost, index):
    """The start-up scan (no index, or verify_episodes) finds damaged records, names them, can skip them."""
    path = _corrupted_copy(clean_dataset, tmp_path / "damaged", damage, keep_index=index == "verified")
    verify = index == "verified"
    with pytest.raises(EpisodeError, match=words) as info:
        make_sft_iterator(_config(path, verify_episodes=verify))
    assert info.value.field == "record" and info.value.episode_id.startswith("train[")
    iterator = make_sft_iterator(_config(path, skip_bad_episodes=True, verify_episodes=verify))
    assert iterator.report.num_skipped == lost and iterator.report.num_used == 3 - lost
    assert words in iterator.report.skipped[0][2]


def test_corrupt_frame_found_when_read_through_the_index(clean_dataset, tmp_path):
    """Without a scan, the CRC32C of every byte range an example reads is checked."""
    source = EpisodeSource(clean_dataset, "train")
    key = "steps/observation/image_front"
    frame_start, _ = example_layout(source.read(0), [key])[key].values[0]
    position = int(source.index.columns["offset"][0]) + frame_start + 3  # inside episode 0's first frame
    path = _corrupted_copy(clean_dataset, tmp_path / "damaged", lambda f, size: _flip_byte(f, position))
    iterator = make_eval_iterator(_config(path))  # starts: nothing is read at start-up
    with pytest.raises(tf.errors.OpError, match=r"train\[0\].*corrupt data \(CRC mismatch\)"):
        next(iterator)  # its first window shows frame 0 of episode 0
    with pytest.raises(EpisodeError, match="corrupt record"):
        make_sft_iterator(_config(path, verify_episodes=True))


def test_undecodable_frame_names_the_episode_camera_and_step(clean_dataset, monkeypatch):
    """Image bytes that pass the CRC but are no image: the error names the frame, not a TF kernel."""
    read_parts = EpisodeSource.read_parts

    def garbled(self, index, keys, frames):
        serialized, images = read_parts(self, index, keys, frames)
        return serialized, [[b"not an image"] * len(steps) for steps in images]

    monkeypatch.setattr(EpisodeSource, "read_parts", garbled)
    with pytest.raises(tf.errors.OpError, match=r"split 'train' episode '[^']+' steps/observation/image_front"
                                                r"\[0\]: the stored bytes are not an image"):
        next(make_eval_iterator(_config(clean_dataset)))


def test_negative_frame_cache_is_refused(clean_dataset):
    with pytest.raises(ValueError, match=r"frame_cache_mb \(-1\) must be >= 0"):
        _config(clean_dataset, frame_cache_mb=-1)
