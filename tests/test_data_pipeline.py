"""The tf.data pipelines against a NumPy reference built from the in-memory episodes."""

import dataclasses
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from rmjax.data import statistics as stats_lib
from rmjax.data.budgets import write_budget_manifest
from rmjax.data.config import DataConfig
from rmjax.data.distinct import BRANCH_FRAME_KEYS, WINDOW_FRAME_KEYS, distinct_frames, distinct_inputs, \
    ordered_pass_capacity, training_capacities
from rmjax.data.pipeline import global_batch, make_eval_iterator, make_pretrain_iterator, make_sft_iterator
from rmjax.sharding import make_mesh

CAMERAS = ("front", "wrist")
REPO = str(pathlib.Path(__file__).resolve().parents[1])
SIZE = 16
H, DELTA = 4, 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    splits = {"train": make_synthetic_episodes(4, T=(9, 14), cameras=CAMERAS, image_size=SIZE, seed=5),
              "test": make_synthetic_episodes(2, T=(8, 10), cameras=CAMERAS, image_size=SIZE, seed=6)}
    path = write_synthetic_dataset(tmp_path_factory.mktemp("pipe"), splits=splits, cameras=CAMERAS, image_size=SIZE,
                                   num_shards=2)  # records are located across shard files
    by_id = {e.episode_id: e for episodes in splits.values() for e in episodes}
    return path, splits, by_id


def _config(path, **overrides):
    base = DataConfig(path, cameras=CAMERAS, image_size=SIZE, window=H, context_delta=DELTA, tau_min=1, tau_max=3,
                      batch_size=4, seed=3)
    return dataclasses.replace(base, **overrides)


def _take(iterator, n):
    return [next(iterator) for _ in range(n)]


def _expected_window(episode, end):
    """NumPy reference of one SFT window ending at ``end``."""
    times = np.arange(end - H - DELTA + 1, end + 1)
    index = np.clip(times, 0, episode.num_steps - 1)
    frames = np.stack([episode.images[c][index] for c in CAMERAS], axis=1)
    window = times[DELTA:]
    pad = window >= 0
    labels = {k: np.where(pad, getattr(episode, k)[np.clip(window, 0, None)], 0) for k in ("phase", "failure",
                                                                                              "completion")}
    return frames, times >= 0, pad, labels, window


def test_sft_windows_match_numpy_reference(dataset):
    path, _, by_id = dataset
    for batch in _take(make_sft_iterator(_config(path)), 3):
        for row in range(4):
            episode = by_id[batch["episode_id"][row].decode()]
            end = int(batch["timestep"][row, -1])
            frames, frame_pad, pad, labels, window = _expected_window(episode, end)
            np.testing.assert_array_equal(batch["frames"][row], frames)
            np.testing.assert_array_equal(batch["frame_pad_mask"][row], frame_pad)
            np.testing.assert_array_equal(batch["pad_mask"][row], pad)
            np.testing.assert_array_equal(batch["timestep"][row], window)
            np.testing.assert_array_equal(batch["label_mask"][row], pad & episode.label_mask[np.clip(window, 0, None)])
            for key, values in labels.items():
                np.testing.assert_array_equal(batch[key][row], values)
            assert batch["instruction"][row].decode() == episode.instruction
        # Pairs: rows 2k / 2k+1 are overlapping windows of one episode.
        for a in range(0, 4, 2):
            b = int(batch["overlap_partner"][a])
            assert b == a + 1 and batch["overlap_partner"][b] == a
            assert batch["episode_id"][a] == batch["episode_id"][b]
            shift = batch["timestep"][b, -1] - batch["timestep"][a, -1]
            assert 1 <= shift < H
            shared = set(batch["timestep"][a][batch["pad_mask"][a]]) & set(batch["timestep"][b])
            mask = batch["overlap_mask"][a]
            assert mask.sum() == len(shared)
            np.testing.assert_array_equal(batch["timestep"][a, batch["overlap_index"][a][mask]],
                                          batch["timestep"][b, batch["overlap_partner_index"][a][mask]])
            assert not batch["overlap_mask"][b].any()  # each pair counted once


def test_overlap_keys_drive_the_overlap_loss(dataset):
    from rmjax.losses.monitor import overlap_loss

    path, _, _ = dataset
    batch = next(make_sft_iterator(_config(path, batch_size=8)))
    partner = batch["overlap_partner"]

    def loss(phase_logits):
        return float(overlap_loss(phase_logits, phase_logits[..., 0], phase_logits[partner],
                                  phase_logits[partner][..., 0], batch["overlap_index"],
                                  batch["overlap_partner_index"], batch["overlap_mask"], 1.0))

    # Logits that depend only on (episode, timestep) agree across windows: L_overlap = 0.
    episode_code = np.array([sum(e) % 97 for e in batch["episode_id"]], np.float32)[:, None]
    consistent = np.sin((episode_code + batch["timestep"])[..., None] * np.arange(1, 8, dtype=np.float32))
    assert loss(jnp.asarray(consistent)) == pytest.approx(0.0, abs=1e-6)
    assert loss(jax.random.normal(jax.random.key(0), consistent.shape)) > 0.01


def test_pretrain_examples_match_numpy_reference(dataset):
    path, splits, by_id = dataset
    stats = stats_lib.load_statistics(path)
    taus = []
    for batch in _take(make_pretrain_iterator(_config(path)), 3):
        for row in range(4):
            episode = by_id[batch["episode_id"][row].decode()]
            t, tau = int(batch["time"][row]), int(batch["tau"][row])
            assert DELTA <= t and 1 <= tau <= 3 and t + tau <= episode.num_steps - 1
            taus.append(tau)
            for key, times in (("context_images", (t - DELTA, t)), ("future_images", (t + tau - DELTA, t + tau))):
                expected = np.stack([np.stack([episode.images[c][u] for c in CAMERAS]) for u in times])
                np.testing.assert_array_equal(batch[key][row], expected)
            np.testing.assert_allclose(batch["state"][row], stats_lib.normalize(episode.state[t], stats["state"]),
                                       rtol=1e-5, atol=1e-5)
            expected_actions = np.zeros((3, episode.action.shape[1]), np.float32)
            expected_actions[:tau] = stats_lib.normalize(episode.action[t:t + tau], stats["action"])
            np.testing.assert_allclose(batch["actions"][row], expected_actions, rtol=1e-5, atol=1e-5)
            np.testing.assert_array_equal(batch["action_mask"][row], np.arange(3) < tau)
    assert len(set(taus)) > 1  # tau is sampled per example


def test_eval_covers_every_timestep_in_order(dataset):
    path, splits, _ = dataset
    iterator = make_eval_iterator(_config(path, split="test", batch_size=3))
    seen = [(e.decode(), int(t)) for batch in iterator
            for e, t, v in zip(batch["episode_id"], batch["timestep"][:, -1], batch["valid"]) if v]
    assert seen == [(e.episode_id, t) for e in splits["test"] for t in range(e.num_steps)]
    assert iterator.num_batches == -(-len(seen) // 3)


def test_eval_windows_carry_the_arm_command_behind_each_frame(dataset):
    """``arm_command`` at window position j is |a_{j-1}| over every action dim but the last (raw,
    not normalised), +inf at j <= 0 (exact: float32 norms of the stored float32 actions)."""
    path, splits, by_id = dataset
    checked = 0
    for batch in make_eval_iterator(_config(path, split="test", batch_size=3)):
        assert batch["arm_command"].shape == batch["timestep"].shape and batch["arm_command"].dtype == np.float32
        for row in np.nonzero(batch["valid"])[0]:
            episode = by_id[batch["episode_id"][row].decode()]
            for j, got in zip(batch["timestep"][row], batch["arm_command"][row]):
                expected = np.inf if j <= 0 else np.linalg.norm(episode.action[j - 1, :-1].astype(np.float32))
                np.testing.assert_allclose(got, expected, rtol=1e-6)
                checked += 1
    assert checked == H * sum(e.num_steps for e in splits["test"])      # every window position of every row
    assert "arm_command" not in next(make_sft_iterator(_config(path)))   # training batches do not read it


def _assert_same_batches(expected, got):
    assert len(expected) == len(got)
    for a, b in zip(expected, got):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_frame_cache_decodes_each_frame_once_and_changes_no_batch(dataset):
    """An ordered pass decodes every frame of the split once (each shows in H + D windows), a
    second pass (``set_state``, as each validation does) none, and the batches are the ones
    of an iterator that decodes every time (``frame_cache_mb=0``)."""
    path, splits, _ = dataset
    config = _config(path, split="test", batch_size=3, num_parallel_reads=1)  # one reader: no race to decode
    uncached = make_eval_iterator(dataclasses.replace(config, frame_cache_mb=0))
    cached = make_eval_iterator(config)
    reference = list(uncached)
    first_pass = list(cached)
    frames_of_split = sum(e.num_steps for e in splits["test"]) * len(CAMERAS)
    assert cached.frame_cache.misses == len(cached.frame_cache) == frames_of_split
    assert uncached.frame_cache.misses > 3 * frames_of_split and len(uncached.frame_cache) == 0
    cached.set_state({"batches_consumed": 0})
    second_pass = list(cached)
    assert cached.frame_cache.misses == frames_of_split
    _assert_same_batches(reference, first_pass)
    _assert_same_batches(reference, second_pass)
    train = _config(path, augment=True)  # training pairs, augmented after the cache
    _assert_same_batches(_take(make_sft_iterator(dataclasses.replace(train, frame_cache_mb=0)), 4),
                         _take(make_sft_iterator(train), 4))


@pytest.mark.parametrize("make", [make_sft_iterator, make_pretrain_iterator])
def test_deterministic_resumable_and_host_sharded(dataset, make):
    path, _, _ = dataset
    config = _config(path, augment=True)
    stream = _take(make(config), 6)
    again = make(config)
    for expected, got in zip(stream[:2], _take(again, 2)):
        for key in expected:
            np.testing.assert_array_equal(expected[key], got[key])
    assert again.get_state() == {"batches_consumed": 2}
    again.set_state({"batches_consumed": 4})  # resume: the uninterrupted stream from batch 4
    for expected, got in zip(stream[4:], _take(again, 2)):
        for key in expected:
            np.testing.assert_array_equal(expected[key], got[key])
    hosts = [make(config, start_batch=1, process_index=p, process_count=2) for p in range(2)]
    for expected, parts in zip(stream[1:3], zip(*[_take(h, 2) for h in hosts])):
        for key in expected:
            np.testing.assert_array_equal(expected[key], np.concatenate([p[key] for p in parts]))
    other_seed = next(make(dataclasses.replace(config, seed=4)))
    assert any(not np.array_equal(stream[0][k], other_seed[k]) for k in stream[0])


def test_augmentation_is_shared_across_frames_and_pairs(tmp_path):
    episodes = make_synthetic_episodes(2, T=10, cameras=("front",), image_size=SIZE, seed=8)
    pattern = np.random.default_rng(0).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    for episode in episodes:  # a static scene: every frame identical
        episode.images["front"] = np.broadcast_to(pattern, episode.images["front"].shape).copy()
    path = write_synthetic_dataset(tmp_path, episodes, cameras=("front",), image_size=SIZE)
    config = DataConfig(path, cameras=("front",), image_size=12, window=H, context_delta=DELTA, batch_size=4,
                        augment=True, crop_scale=0.75, brightness=0.2)
    batch = next(make_sft_iterator(config))
    assert batch["frames"].shape == (4, H + DELTA, 1, 12, 12, 3)
    for row in range(4):
        assert (batch["frames"][row] == batch["frames"][row, :1]).all()
    np.testing.assert_array_equal(batch["frames"][0], batch["frames"][1])  # a pair shares its augmentation
    assert not np.array_equal(batch["frames"][0], batch["frames"][2])
    plain = next(make_sft_iterator(dataclasses.replace(config, augment=False)))
    assert plain["frames"].shape == (4, H + DELTA, 1, 12, 12, 3)  # resized
    assert abs(float(plain["frames"].mean()) - float(pattern.mean())) < 3.0


def test_label_budget_filters_episodes(dataset, tmp_path):
    path, splits, _ = dataset
    chosen = [splits["train"][1].episode_id, splits["train"][3].episode_id]
    write_budget_manifest(path, {"2": chosen, "4": [e.episode_id for e in splits["train"]]}, nested=["2", "4"])
    iterator = make_sft_iterator(_config(path, label_budget="2"))
    assert iterator.table.episode_ids == chosen
    assert iterator.report.num_outside_budget == 2
    assert {e.decode() for b in _take(iterator, 4) for e in b["episode_id"]} <= set(chosen)
    with pytest.raises(ValueError, match="not inside"):
        write_budget_manifest(path, {"2": chosen, "1": [splits["train"][0].episode_id]}, nested=["1", "2"])
    write_budget_manifest(path, {"x": ["no_such_episode"]})
    with pytest.raises(ValueError, match="no_such_episode"):
        make_sft_iterator(_config(path, label_budget="x"))
    with pytest.raises(KeyError, match="'2'"):
        make_sft_iterator(_config(path, label_budget="2"))


def test_global_batch_on_a_mesh(dataset):
    path, _, _ = dataset
    mesh = make_mesh({"data": 2, "fsdp": 4})
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(("data", "fsdp")))
    batch = next(make_sft_iterator(_config(path, batch_size=8)))
    arrays = global_batch(batch, sharding)
    assert arrays["frames"].shape == batch["frames"].shape and arrays["frames"].sharding == sharding
    np.testing.assert_array_equal(np.asarray(arrays["frames"]), batch["frames"])
    assert arrays["episode_id"] is batch["episode_id"]


def test_config_from_a_config_dict():
    import ml_collections

    values = ml_collections.ConfigDict(dict(dataset_dir="/data/x", cameras=["front"], image_size=[96, 128],
                                            spec=dict(image_keys={"front": "steps/observation/image"},
                                                      state_key=None)))
    config = DataConfig.from_dict(values.to_dict())
    assert config.cameras == ("front",) and config.image_size == (96, 128)
    assert config.dataset_spec.image_keys == {"front": "steps/observation/image"} and config.spec.state_key is None
    with pytest.raises(ValueError, match="tau_min"):
        DataConfig("/data/x", cameras=("front",), tau_min=5, tau_max=2)


_EXIT_SCRIPT = """
import sys
from rmjax.data.config import DataConfig
from rmjax.data.pipeline import make_pretrain_iterator
iterator = make_pretrain_iterator(DataConfig(sys.argv[1], cameras=("front", "wrist"), image_size=16, window=4,
                                             context_delta=2, tau_min=1, tau_max=3, batch_size=4, seed=3))
next(iterator)
print("read one batch", flush=True)
"""


def test_a_program_that_leaves_an_iterator_open_still_exits(dataset):
    """A tf.data iterator left open at the program's end (prefetch threads inside
    from_generator / numpy_function) once hung the interpreter's finalisation forever; the
    pipeline now closes every open iterator at exit. 120 s is ~6x this subprocess's run."""
    path, _, _ = dataset
    result = subprocess.run([sys.executable, "-c", _EXIT_SCRIPT, path], capture_output=True, text=True,
                            timeout=120, cwd=REPO, env=dict(os.environ, PYTHONPATH=REPO))
    assert result.returncode == 0 and "read one batch" in result.stdout, result.stderr[-2000:]


@pytest.mark.parametrize("batch_size", [3, 5])
def test_ordered_pass_batches_fit_the_distinct_frame_bound(dataset, batch_size):
    """Every batch of an eval pass (episodes of 8-14 steps across batch boundaries, padding rows at
    the end) holds at most B + H + D - 1 distinct frames, so the towers never fall back to B * (H + D)."""
    path, _, _ = dataset
    capacity = ordered_pass_capacity(batch_size, H + DELTA)
    for batch in make_eval_iterator(_config(path, split="train", batch_size=batch_size)):
        source, index = distinct_frames(batch["frames"], capacity)
        flat = batch["frames"].reshape(-1, *batch["frames"].shape[2:])
        np.testing.assert_array_equal(flat[source][index], batch["frames"])


def test_training_pairs_rebuild_from_their_distinct_frames(dataset):
    """Shuffled SFT batches of overlapping pairs (B = 8: 4 pairs of H = 4 windows, 16 + sum of
    the shifts distinct window frames of 32): each tower's entries at the training capacity
    rebuild the batch's frames exactly, and most batches need fewer slots than every frame."""
    path, _, _ = dataset
    iterator = make_sft_iterator(_config(path, split="train", batch_size=8))
    saved = 0
    for batch in _take(iterator, 12):
        inputs = distinct_inputs(batch["frames"], DELTA, True, ordered=False)
        for (source, index), frames in ((WINDOW_FRAME_KEYS, batch["frames"][:, DELTA:]),
                                        (BRANCH_FRAME_KEYS, batch["frames"])):
            if source in inputs:
                assert inputs[source].shape[0] in training_capacities(frames.shape[0] * frames.shape[1])
                flat = frames.reshape(-1, *frames.shape[2:])
                np.testing.assert_array_equal(flat[inputs[source]][inputs[index]], frames)
        saved += WINDOW_FRAME_KEYS[0] in inputs
    assert saved >= 6, f"only {saved} of 12 batches held fewer distinct window frames than 24"


@pytest.mark.parametrize("make", [make_sft_iterator, make_pretrain_iterator, make_eval_iterator])
def test_pipelines_run_without_the_autotune_model_thread(dataset, make):
    """Every size of the pipeline is explicit; with autotuning on, tearing an iterator down waits
    for its model thread's backoff sleep (stalls of up to a minute at the end of eval passes)."""
    path, _, _ = dataset
    iterator = make(_config(path, split="train"))
    assert iterator._build(0).options().autotune.enabled is False
