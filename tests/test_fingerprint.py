"""Dataset fingerprints: the writer's digests equal the stored data's, and a comparison names
the episode and part (trajectories or frames) that differ between two builds."""

import copy
import dataclasses
import hashlib
import json
import shutil

import numpy as np
import pytest

from data_pipelines import fingerprint as fingerprint_cli
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from rmjax.data import schema
from rmjax.data.fingerprint import compare, episode_digests, load_fingerprint

CAMERAS = ("front", "wrist")


def _splits(seed=1):
    return {"train": make_synthetic_episodes(4, T=(9, 13), cameras=CAMERAS, image_size=16, seed=seed),
            "validation": make_synthetic_episodes(2, T=(9, 13), cameras=CAMERAS, image_size=16, seed=seed + 1)}


def _write(directory, splits):
    return write_synthetic_dataset(directory, splits=splits, cameras=CAMERAS, image_size=16)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    splits = _splits()
    return _write(tmp_path_factory.mktemp("fingerprint"), splits), splits


def test_stored_fingerprint_equals_the_data_read_back(written, capsys):
    path, splits = written
    stored = load_fingerprint(path)
    assert stored["cameras"] == sorted(CAMERAS) and stored["labelled"]
    assert {s: sorted(e["episodes"]) for s, e in stored["splits"].items()} == {
        s: sorted(e.episode_id for e in episodes) for s, episodes in splits.items()}
    assert fingerprint_cli.compute_fingerprint(path) == stored  # PNG is lossless: the same pixels
    assert fingerprint_cli.main([path, "--verify", "--against", path]) == 0
    assert "DIFFERENT" not in capsys.readouterr().out


def test_digest_of_an_episode_against_plain_hashlib():
    """The format, written out by hand for one episode (a change to it must bump VERSION)."""
    episode = make_synthetic_episodes(1, T=5, cameras=CAMERAS, image_size=8, seed=3)[0]

    def field(h, name, array):
        array = np.asarray(array)
        h.update(f"{name}|{array.dtype.str}|{array.shape}|".encode() + array.tobytes())

    trajectories = hashlib.sha256()
    for name in ("episode_id", "task", "instruction", "failure_type"):
        trajectories.update(f"{name}|{getattr(episode, name)}|".encode())
    field(trajectories, "seed", np.int64(episode.seed))
    field(trajectories, "action_repeat", np.int32(episode.action_repeat))
    field(trajectories, "success", np.uint8(episode.success))
    for name in ("state", "action", "reward"):
        field(trajectories, name, getattr(episode, name).astype("<f4"))
    for name in ("phase", "failure", "completion"):
        field(trajectories, name, getattr(episode, name).astype("<i4"))
    field(trajectories, "label_mask", episode.label_mask.astype(np.uint8))
    frames = hashlib.sha256()
    for camera in sorted(CAMERAS):
        field(frames, f"image_{camera}", episode.images[camera])
    assert episode_digests(episode, CAMERAS, labelled=True) == {
        "trajectories": trajectories.hexdigest(), "frames": frames.hexdigest()}
    # unlabelled: the labels do not count; the camera order does not matter
    unlabelled = episode_digests(dataclasses.replace(episode, phase=None, failure=None, completion=None,
                                                     label_mask=None), CAMERAS[::-1], labelled=False)
    assert unlabelled["frames"] == frames.hexdigest() and unlabelled["trajectories"] != trajectories.hexdigest()


def test_the_write_order_does_not_change_the_digest(written, tmp_path):
    path, splits = written
    reversed_path = _write(tmp_path, {name: episodes[::-1] for name, episodes in splits.items()})
    assert load_fingerprint(reversed_path) == load_fingerprint(path)
    assert compare(load_fingerprint(path), load_fingerprint(reversed_path)) == []


def test_compare_names_the_episode_and_part_that_differ(written, tmp_path, capsys):
    path, splits = written
    rendered = copy.deepcopy(splits)
    target = sorted(rendered["train"], key=lambda e: e.episode_id)[1]
    target.images["wrist"][3, 0, 0, 0] ^= 1                  # one pixel of one frame: another renderer
    simulated = copy.deepcopy(splits)
    moved = simulated["validation"][0]
    moved.state[2, 0] = np.nextafter(moved.state[2, 0], np.float32(np.inf))  # one ulp of one state
    first = load_fingerprint(path)

    rendered_path = _write(tmp_path / "rendered", rendered)
    assert compare(first, load_fingerprint(rendered_path)) == [
        f"split 'train': frames differ in 1 of 4 episodes (first: {target.episode_id})"]
    simulated_path = _write(tmp_path / "simulated", simulated)
    assert compare(first, load_fingerprint(simulated_path)) == [
        f"split 'validation': trajectories differ in 1 of 2 episodes (first: {moved.episode_id})"]
    assert fingerprint_cli.main([rendered_path, "--against", path]) == 1
    assert f"DIFFERENT against {path}: split 'train': frames differ" in capsys.readouterr().out

    fewer = _write(tmp_path / "fewer", {"train": splits["train"][:3]})
    assert compare(first, load_fingerprint(fewer)) == [
        f"split 'train': 1 episode only in the first (first: {splits['train'][3].episode_id})",
        "split 'validation': only in the first"]


def test_verify_catches_stored_data_that_no_longer_matches(written, tmp_path, capsys):
    """A fingerprint.json that is not the data's (here: another build's) fails ``--verify``."""
    path, splits = written
    rendered = copy.deepcopy(splits)
    rendered["train"][0].images["front"][0] //= 2
    other = _write(tmp_path, rendered)
    (tmp_path / "stale.json").write_text(json.dumps(load_fingerprint(path)))
    fingerprint_file = fingerprint_cli.fingerprint_path(other)
    fingerprint_file.write_text((tmp_path / "stale.json").read_text())
    assert fingerprint_cli.main([other]) == 0                # without --verify: the stored digests
    assert fingerprint_cli.main([other, "--verify"]) == 1
    assert "DIFFERENT stored fingerprint: split 'train': frames differ in 1 of 4" in capsys.readouterr().out


def test_write_stores_the_fingerprint_of_an_older_dataset(written, tmp_path, capsys):
    path, _ = written
    older = tmp_path / "older"
    shutil.copytree(path, older)
    (older / schema.FINGERPRINT_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="data_pipelines.fingerprint DATASET --write"):
        load_fingerprint(str(older))
    with pytest.raises(FileNotFoundError, match="not a tfds dataset directory"):
        fingerprint_cli.main([str(tmp_path / "nothing")])
    assert fingerprint_cli.main([str(older), "--write"]) == 0
    assert load_fingerprint(str(older)) == load_fingerprint(path)
    assert fingerprint_cli.main([str(older), "--write"]) == 0
    assert "exists: not written" in capsys.readouterr().out
