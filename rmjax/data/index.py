"""The episode index of an RLDS split: what start-up needs, and where every frame lies.

Written once (by ``data_pipelines.rlds_writer`` after writing, or for an existing dataset by
``python -m data_pipelines.build_index --dataset DIR``), so that start-up reads one small
file per split instead of every episode, and an example reads only the bytes of the frames
and features it uses. Beside the data, in ``episode_index/``::

  <split>.json    read at start-up; per episode (columns, tfds order): shard, record offset
                  and length, num_steps, offset and CRC32C of its layout block; the first
                  value of every string feature (episode id, instruction, task, ...);
                  statistics of every float step feature over the split; records that could
                  not be indexed (``problems``); ``validated``: the writer checked every
                  episode (``rmjax.data.validation.validate_episode``).
  <split>.layout  read per example (one block per episode, little-endian uint32 rows
                  ``(offset in the record, length, CRC32C)``): one row per feature (its map
                  entry, in the JSON's ``features`` order), then ``num_steps`` rows per image
                  feature (each encoded frame, ``image_keys`` order).

Nothing in the RLDS files changes: tfds reads the dataset as before, and a dataset without
an index is still read (by scanning it at start-up).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence

import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds
from etils import epath

from rmjax.data.records import CRC_BYTES, RangeReader, crc32c, example_layout, index_tfrecord, masked_crc
from rmjax.data.statistics import RunningStatistics

INDEX_DIR = "episode_index"
FORMAT = "rmjax.episode_index"
VERSION = 1
ROW = np.dtype([("offset", "<u4"), ("length", "<u4"), ("crc", "<u4")])
COLUMNS = ("shard", "offset", "length", "num_steps", "layout_offset", "layout_crc")


def index_path(dataset_dir: str, split: str) -> epath.Path:
    return epath.Path(dataset_dir) / INDEX_DIR / f"{split}.json"


def image_keys_of(features: tfds.features.FeaturesDict) -> list[str]:
    """The flat keys of the Image features under ``steps/`` (sorted)."""
    return sorted(key for key, feature in _flat(features).items()
                  if key.startswith("steps/") and isinstance(feature, tfds.features.Image))


def _flat(feature, prefix: str = "") -> dict:
    if isinstance(feature, tfds.features.Dataset):
        feature = feature.feature
    if isinstance(feature, tfds.features.FeaturesDict):
        return {k: v for name, child in feature.items() for k, v in _flat(child, f"{prefix}{name}/").items()}
    return {prefix.rstrip("/"): feature}


@dataclasses.dataclass
class EpisodeIndex:
    """One split's index as loaded at start-up (the layout file is read per example).

    ``columns``: ``COLUMNS`` -> int64 ``[E]``; ``text``: string feature -> ``[E]`` first values;
    ``shards``: shard file names (``columns["shard"]`` indexes them); ``problems``:
    ``(position, description)`` of records left out; ``statistics``: float step feature ->
    mean/std/min/max.
    """

    split: str
    features: list[str]
    image_keys: list[str]
    shards: list[str]
    shard_records: list[int]
    columns: dict[str, np.ndarray]
    text: dict[str, list[str]]
    statistics: dict[str, dict]
    problems: list[tuple[str, str]]
    validated: bool
    layout_path: str

    def __len__(self) -> int:
        return len(self.columns["offset"])

    def layout_ranges(self, reader: RangeReader, index: int) -> np.ndarray:
        """Episode ``index``'s layout rows (``ROW`` structured array), CRC-checked."""
        num_rows = len(self.features) + len(self.image_keys) * int(self.columns["num_steps"][index])
        (block,) = reader.read_checked(self.layout_path, 0, [(int(self.columns["layout_offset"][index]),
                                                              num_rows * ROW.itemsize,
                                                              int(self.columns["layout_crc"][index]))],
                                       f"{self.split}[{index}]")
        return np.frombuffer(block, ROW)


def load_index(dataset_dir: str, split: str) -> EpisodeIndex | None:
    """The index of ``split``, or None when the dataset has none (errors name the file)."""
    path = index_path(dataset_dir, split)
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not a JSON episode index ({error}); rebuild it with "
                         "python -m data_pipelines.build_index") from None
    if data.get("format") != FORMAT or data.get("version") != VERSION:
        raise ValueError(f"{path}: format {data.get('format')!r} version {data.get('version')!r}, expected "
                         f"{FORMAT!r} version {VERSION}; rebuild it with python -m data_pipelines.build_index")
    columns = {name: np.asarray(data["episodes"][name], np.int64) for name in COLUMNS}
    return EpisodeIndex(split=split, features=data["features"], image_keys=data["image_keys"], shards=data["shards"],
                        shard_records=data["shard_records"], columns=columns, text=data["text"],
                        statistics=data["statistics"], problems=[tuple(p) for p in data["problems"]],
                        validated=bool(data["validated"]), layout_path=str(path.parent / data["layout_file"]))


def write_index(dataset_dir: str, splits: Sequence[str] | None = None, *, validated: bool = False) -> list[str]:
    """Reads every record of ``splits`` (default: all) once and writes their indexes; returns the paths.

    ``validated``: the caller checked every episode's content (the writer does); an index built
    for an existing dataset says False. Records that fail their CRC, are truncated, or whose
    step features disagree on the number of steps are listed as problems, not indexed.
    """
    builder = tfds.builder_from_directory(dataset_dir)
    features = builder.info.features
    example_spec = features.tf_example_spec
    image_keys = image_keys_of(features)
    text_keys = sorted(k for k, s in example_spec.items() if s.dtype == tf.string and k not in image_keys)
    float_keys = sorted(k for k, s in example_spec.items() if s.dtype == tf.float32 and k.startswith("steps/")
                        and len(s.shape) <= 1)
    per_step = {k: int(np.prod(s.shape)) for k, s in example_spec.items() if k.startswith("steps/")}
    keys = sorted(example_spec)
    reader = RangeReader()
    paths = []
    try:
        for split in splits or list(builder.info.splits):
            paths.append(_write_split(dataset_dir, builder.info.splits[split], reader, keys, image_keys, text_keys,
                                      float_keys, per_step, validated))
    finally:
        reader.close()
    return paths


def _write_split(dataset_dir, split_info, reader, keys, image_keys, text_keys, float_keys, per_step, validated):
    split = split_info.name
    directory = epath.Path(dataset_dir) / INDEX_DIR
    directory.mkdir(parents=True, exist_ok=True)
    layout_name = f"{split}.layout"
    columns = {name: [] for name in COLUMNS}
    text = {key: [] for key in text_keys}
    stats = {key: RunningStatistics(max(per_step[key], 1)) for key in float_keys}
    float_spec = {key: tf.io.FixedLenSequenceFeature([per_step[key]] if per_step[key] > 1 else [], tf.float32,
                                                     allow_missing=True) for key in float_keys}
    problems, shards, shard_records, position, layout_offset = [], [], [], 0, 0
    with (directory / layout_name).open("wb") as layout_file:
        for instruction in split_info.file_instructions:
            records, problem = index_tfrecord(instruction.filename, instruction.examples_in_shard)
            shards.append(epath.Path(instruction.filename).name)
            shard_records.append(instruction.examples_in_shard)
            for location in records[instruction.skip: instruction.skip + instruction.take]:
                data = reader.read(location.path, location.offset, location.length + CRC_BYTES, f"{split}[{position}]")
                record, stored_crc = data[:-CRC_BYTES], int.from_bytes(data[-CRC_BYTES:], "little")
                position += 1
                if masked_crc(record) != stored_crc:
                    problems.append((f"{split}[{len(columns['offset'])}]", f"corrupt record (data CRC mismatch) in "
                                     f"{location.path} at byte {location.offset}"))
                    continue
                layout = example_layout(record, image_keys + text_keys)
                steps = {key: layout[key].count // max(per_step[key], 1) if key in layout else 0 for key in per_step}
                if len(set(steps.values())) > 1:
                    problems.append((f"{split}[{len(columns['offset'])}]", f"step features disagree on the number "
                                     f"of steps: {steps}"))
                    continue
                num_steps = next(iter(steps.values()), 0)
                block = _layout_block(record, layout, keys, image_keys)
                layout_file.write(block)
                values = [len(shards) - 1, location.offset, location.length, num_steps, layout_offset, crc32c(block)]
                for name, value in zip(COLUMNS, values):
                    columns[name].append(value)
                layout_offset += len(block)
                for key in text_keys:
                    first = layout[key].values[0] if key in layout and layout[key].values else None
                    text[key].append("" if first is None else record[first[0]:first[1]].decode("utf-8"))
                parsed = tf.io.parse_single_example(record, float_spec)
                for key in float_keys:
                    stats[key].update(parsed[key].numpy().reshape(num_steps, -1))
            if problem is not None:
                problems.append((f"{split}[{len(columns['offset'])}]", problem))
    summary = {"format": FORMAT, "version": VERSION, "split": split, "validated": validated,
               "num_records": position, "features": keys, "image_keys": image_keys, "shards": shards,
               "shard_records": shard_records, "layout_file": layout_name, "episodes": columns, "text": text,
               "statistics": {key: s.as_dict() for key, s in stats.items() if s.count},
               "problems": [list(p) for p in problems]}
    path = index_path(dataset_dir, split)
    path.write_text(json.dumps(summary))
    logging.info("indexed %s: %d episodes, %d problems", path, len(columns["offset"]), len(problems))
    return str(path)


def _layout_block(record: bytes, layout, keys, image_keys) -> bytes:
    rows = []
    for key in keys:
        if key in layout:
            start, end = layout[key].entry
            rows.append((start, end - start, crc32c(record[start:end])))
        else:
            rows.append((0, 0, 0))
    for key in image_keys:
        rows.extend((start, end - start, crc32c(record[start:end])) for start, end in layout[key].values)
    return np.asarray(rows, "<u4").tobytes()
