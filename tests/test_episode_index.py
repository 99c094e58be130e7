"""The episode index: byte layouts against protobuf, the indexed start-up against the scan, and
the pipelines with and without an index (same batches, bit for bit, whatever the parallelism)."""

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest
import tensorflow as tf

from data_pipelines import build_index
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from rmjax.data.config import DataConfig, rmjax_spec
from rmjax.data.index import INDEX_DIR, index_path, load_index
from rmjax.data.pipeline import make_eval_iterator, make_pretrain_iterator, make_sft_iterator
from rmjax.data.reader import EpisodeSource, index_table, scan_split
from rmjax.data import records
from rmjax.data.records import example_layout, join_entries

CAMERAS = ("front", "wrist")
SIZE = 16


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """(indexed dataset, the same files without an index, the episodes)."""
    episodes = make_synthetic_episodes(3, T=(24, 40), cameras=CAMERAS, image_size=SIZE, seed=2)
    indexed = write_synthetic_dataset(tmp_path_factory.mktemp("indexed"), episodes, cameras=CAMERAS, image_size=SIZE,
                                      num_shards=2)
    plain = str(tmp_path_factory.mktemp("plain") / "synthetic")
    shutil.copytree(indexed, plain)
    shutil.rmtree(os.path.join(plain, INDEX_DIR))
    return indexed, plain, episodes


def _config(path, **overrides):
    return dataclasses.replace(DataConfig(path, cameras=CAMERAS, image_size=SIZE, window=4, context_delta=2,
                                          tau_max=3, batch_size=4, seed=1, augment=True), **overrides)


def test_layout_matches_protobuf(datasets):
    indexed, _, _ = datasets
    record = EpisodeSource(indexed, "train").read(0)
    example = tf.train.Example.FromString(record).features.feature
    image_key = "steps/observation/image_front"
    layout = example_layout(record, [image_key])
    assert set(layout) == set(example)
    for key, feature in layout.items():
        entry = record[feature.entry[0]:feature.entry[1]]
        assert tf.train.Example.FromString(join_entries([entry])).features.feature[key] == example[key], key
        values = getattr(example[key], f"{feature.kind}_list").value
        assert feature.count == len(values), key
    frames = [record[start:end] for start, end in layout[image_key].values]
    assert frames == list(example[image_key].bytes_list.value)
    both = join_entries([record[slice(*layout[k].entry)] for k in ("steps/action", "steps/phase")])
    assert set(tf.train.Example.FromString(both).features.feature) == {"steps/action", "steps/phase"}


def test_index_table_equals_the_scan(datasets):
    indexed, _, episodes = datasets
    source = EpisodeSource(indexed, "train")
    spec = rmjax_spec(CAMERAS)
    from_index = index_table(source, spec, min_steps=6)
    scanned = scan_split(source, spec, CAMERAS, min_steps=6)
    for field in ("episode_ids", "instructions", "tasks"):
        assert getattr(from_index, field) == getattr(scanned, field)
    np.testing.assert_array_equal(from_index.record_index, scanned.record_index)
    np.testing.assert_array_equal(from_index.num_steps, [e.num_steps for e in episodes])
    for key, values in (("state", np.concatenate([e.state for e in episodes])),
                        ("action", np.concatenate([e.action for e in episodes]))):
        for name, reference in (("mean", values.mean(0)), ("std", values.std(0)), ("min", values.min(0)),
                                ("max", values.max(0))):
            np.testing.assert_allclose(from_index.statistics[key][name], reference, rtol=1e-5, atol=1e-6)
    long_only = index_table(source, spec, min_steps=min(e.num_steps for e in episodes) + 1, skip_bad_episodes=True)
    assert from_index.report.num_used - long_only.report.num_used == 1
    assert "fewer than" in long_only.report.skipped[0][2]


def test_build_index_for_an_existing_dataset(datasets, tmp_path):
    indexed, plain, _ = datasets
    copy = str(tmp_path / "copy")
    shutil.copytree(plain, copy)
    assert load_index(copy, "train") is None
    (path,) = build_index.main(["--dataset", copy])
    built, written = (json.loads(index_path(d, "train").read_text()) for d in (copy, indexed))
    assert built.pop("validated") is False and written.pop("validated") is True
    assert built == written
    with open(os.path.join(copy, INDEX_DIR, "train.layout"), "rb") as f, \
            open(os.path.join(indexed, INDEX_DIR, "train.layout"), "rb") as g:
        assert f.read() == g.read()
    written["shard_records"] = [1, 1]  # a rewritten dataset: the index no longer matches
    index_path(copy, "train").write_text(json.dumps({**written, "validated": False}))
    with pytest.raises(ValueError, match="does not match dataset_info.json.*build_index"):
        EpisodeSource(copy, "train")


@pytest.mark.parametrize("make", [make_sft_iterator, make_pretrain_iterator, make_eval_iterator])
def test_same_batches_with_and_without_index_at_any_parallelism(datasets, make):
    indexed, plain, _ = datasets
    reference = make(_config(plain, num_parallel_reads=1, num_parallel_calls=1))
    assert reference.indexed is False
    expected = [next(reference) for _ in range(3)]
    for config in (_config(indexed), _config(indexed, num_parallel_reads=5, num_parallel_calls=3)):
        iterator = make(config)
        assert iterator.indexed
        for want, got in zip(expected, [next(iterator) for _ in range(3)]):
            assert want.keys() == got.keys()
            for key in want:
                np.testing.assert_array_equal(want[key], got[key], err_msg=key)
        iterator.set_state({"batches_consumed": 1})  # exact resume through the index
        resumed = next(iterator)
        for key in expected[1]:
            np.testing.assert_array_equal(expected[1][key], resumed[key], err_msg=key)


def test_an_example_reads_only_its_bytes(datasets, monkeypatch):
    indexed, _, episodes = datasets
    monkeypatch.setattr(records, "MERGE_GAP", 0)  # no read-ahead: exactly the requested bytes
    source = EpisodeSource(indexed, "train")
    lengths = []
    original = source._reader.read
    monkeypatch.setattr(source._reader, "read", lambda path, offset, length, what: lengths.append(length) or
                        original(path, offset, length, what))
    keys = ["steps/action", "steps/observation/state"]
    frames = {"steps/observation/image_front": np.array([3, 7]), "steps/observation/image_wrist": np.array([3, 7])}
    serialized, images = source.read_parts(0, keys, frames)
    whole = EpisodeSource(indexed, "train", use_index=False).read(0)
    layout = example_layout(whole, frames)
    assert images == [[whole[slice(*layout[k].values[t])] for t in (3, 7)] for k in frames]
    assert set(tf.train.Example.FromString(serialized).features.feature) == set(keys)
    layout_block, *data = lengths
    assert layout_block == (len(source.index.features) + len(CAMERAS) * episodes[0].num_steps) * 12
    assert sum(data) == sum(len(f) for camera in images for f in camera) + sum(
        layout[k].entry[1] - layout[k].entry[0] for k in keys)
    assert sum(data) < len(whole) / 2
