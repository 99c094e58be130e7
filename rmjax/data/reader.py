"""Random access to the episodes of one RLDS split, and the one-time scan that checks them.

tfds stores an RLDS split as TFRecord shards of one serialized episode each. ``EpisodeSource``
indexes the shards once (walking the record headers, no decoding), so the pipelines can read
episode ``i`` directly: this is what makes the example order a pure function of the seed and
lets a resumed run skip to batch ``k`` without reading anything before it. Every read checks
the record's CRC32C, so a truncated or corrupt record is caught with the episode named.

``scan_split`` reads each episode once (images stay encoded), checks it (finite state and
action, labels inside the vocabulary, a non-empty instruction, every camera present with one
frame per step at the declared size, at least ``min_steps`` steps), applies the label
budget, and returns an ``EpisodeTable`` (what the samplers need) with a ``ScanReport`` of the
episodes skipped and why.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import os
import struct
from collections.abc import Iterable, Sequence

import google_crc32c
import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds
from PIL import Image
from tqdm import tqdm

from rmjax.data import schema
from rmjax.data.config import DatasetSpec, rmjax_spec
from rmjax.data.statistics import RunningStatistics
from rmjax.data.validation import EpisodeError, check_finite, check_labels

_HEADER = struct.Struct("<QI")  # record length, masked CRC32C of the length
_CRC_BYTES = 4


def _masked_crc(data: bytes) -> int:
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


@dataclasses.dataclass(frozen=True)
class RecordLocation:
    """Where one serialized episode lies: ``path``, byte ``offset`` of the data, ``length``."""

    path: str
    offset: int
    length: int


def index_tfrecord(path: str, expected: int | None = None) -> tuple[list[RecordLocation], str | None]:
    """Walks a TFRecord file's headers; returns the records and a problem (or None).

    A truncated tail or a corrupt length header ends the walk: the records before it are
    returned, with the problem described (including how many of ``expected`` are lost).
    """
    size = os.path.getsize(path)
    records, offset = [], 0
    with open(path, "rb") as f:
        while offset < size:
            header = f.read(_HEADER.size)
            if len(header) < _HEADER.size:
                return records, _lost(path, offset, "truncated record header", len(records), expected)
            length, length_crc = _HEADER.unpack(header)
            if _masked_crc(header[:8]) != length_crc:
                return records, _lost(path, offset, "corrupt record header (length CRC mismatch)", len(records),
                                      expected)
            data_offset = offset + _HEADER.size
            end = data_offset + length + _CRC_BYTES
            if end > size:
                return records, _lost(path, offset, f"truncated record ({size - data_offset} of {length} bytes)",
                                      len(records), expected)
            records.append(RecordLocation(path, data_offset, length))
            offset = end
            f.seek(offset)
    if expected is not None and len(records) != expected:
        return records, f"{path}: holds {len(records)} records, dataset_info.json says {expected}"
    return records, None


def _lost(path, offset, what, found, expected):
    lost = "" if expected is None else f"; {expected - found} of {expected} episodes in this shard are lost"
    return f"{path} at byte {offset}: {what}{lost}"


class EpisodeSource:
    """The records of one split of an RLDS dataset, readable by index.

    Attributes:
      features: the tfds ``FeaturesDict``; ``example_spec`` its flat ``tf.io`` parse spec.
      locations: one ``RecordLocation`` per readable episode, in tfds order.
      problems: ``(position, description)`` for records that could not be located.
    """

    def __init__(self, dataset_dir: str, split: str):
        self._files: dict[str, int] = {}  # path -> file descriptor
        if not os.path.exists(os.path.join(dataset_dir, "dataset_info.json")):
            raise FileNotFoundError(f"{dataset_dir} is not a tfds dataset directory (no dataset_info.json)")
        builder = tfds.builder_from_directory(dataset_dir)
        if split not in builder.info.splits:
            raise ValueError(f"split {split!r} is not in {dataset_dir}; it has {sorted(builder.info.splits)}")
        self.dataset_dir = dataset_dir
        self.split = split
        self.features = builder.info.features
        self.example_spec = self.features.tf_example_spec
        self.locations: list[RecordLocation] = []
        self.problems: list[tuple[str, str]] = []
        for instruction in builder.info.splits[split].file_instructions:
            records, problem = index_tfrecord(instruction.filename, instruction.examples_in_shard)
            records = records[instruction.skip: instruction.skip + instruction.take]
            self.locations.extend(records)
            if problem is not None:
                self.problems.append((f"{split}[{len(self.locations)}]", problem))

    def __len__(self) -> int:
        return len(self.locations)

    def read(self, index: int) -> bytes:
        """The serialized episode ``index``; raises EpisodeError on a CRC mismatch."""
        location = self.locations[index]
        descriptor = self._files.get(location.path)
        if descriptor is None:
            descriptor = self._files[location.path] = os.open(location.path, os.O_RDONLY)
        # pread: no shared file position, so concurrent readers (a resumed iterator while the
        # previous one's prefetch thread winds down) cannot interfere.
        data = os.pread(descriptor, location.length + _CRC_BYTES, location.offset)
        if len(data) != location.length + _CRC_BYTES:
            raise EpisodeError(f"{self.split}[{index}]", "record", f"{location.path} was truncated after indexing")
        (stored_crc,) = struct.unpack("<I", data[location.length:])
        data = data[: location.length]
        if _masked_crc(data) != stored_crc:
            raise EpisodeError(f"{self.split}[{index}]", "record",
                               f"corrupt record (data CRC mismatch) in {location.path} at byte {location.offset}")
        return data

    def close(self) -> None:
        for descriptor in self._files.values():
            os.close(descriptor)
        self._files.clear()

    def __del__(self):
        self.close()


def resolve_spec(spec: DatasetSpec | None, cameras: Sequence[str] | None, source: EpisodeSource) -> DatasetSpec:
    """The spec to read ``source`` with; checks every key exists (naming the missing ones)."""
    if spec is None:
        if cameras is None:
            raise ValueError("pass `cameras` or a DatasetSpec")
        spec = rmjax_spec(cameras, labelled=f"steps/{schema.LABEL_MASK_KEY}" in source.example_spec)
    keys = {f"image_keys[{c!r}]": key for c, key in spec.image_keys.items()}
    keys.update(state_key=spec.state_key, action_key=spec.action_key, instruction_key=spec.instruction_key,
                episode_id_key=spec.episode_id_key, task_key=spec.task_key)
    keys.update({f"label_keys[{name!r}]": key for name, key in spec.label_keys.items()})
    missing = {field: key for field, key in keys.items() if key is not None and key not in source.example_spec}
    if missing:
        raise KeyError(f"{source.dataset_dir}: keys {missing} are not in the dataset; it has "
                       f"{sorted(source.example_spec)}")
    return spec


def parse_spec(spec: DatasetSpec, example_spec: dict, cameras: Sequence[str], *, with_text: bool = True) -> dict:
    """The subset of the flat parse spec the pipelines need, keyed by the dataset's keys.

    Images, action, state and labels; with ``with_text`` also instruction, id and task.
    """
    keys = [spec.image_keys[c] for c in cameras] + [spec.action_key]
    text_keys = (spec.instruction_key, spec.episode_id_key, spec.task_key) if with_text else ()
    keys += [k for k in (spec.state_key, *text_keys) if k is not None]
    keys += list(spec.label_keys.values())
    return {key: example_spec[key] for key in dict.fromkeys(keys)}


def declared_image_shape(source: EpisodeSource, spec: DatasetSpec, camera: str) -> tuple[int, int] | None:
    """``(height, width)`` the dataset declares for a camera, or None when not fixed."""
    feature = source.features
    for part in spec.image_keys[camera].split("/"):
        feature = feature[part]
    shape = getattr(feature, "shape", None)
    if shape is None or len(shape) != 3 or shape[0] is None or shape[1] is None:
        return None
    return int(shape[0]), int(shape[1])


@dataclasses.dataclass
class ScanReport:
    """What the scan found: ``skipped`` lists ``(episode, field, problem)`` of dropped episodes."""

    num_records: int = 0
    num_used: int = 0
    num_outside_budget: int = 0
    skipped: list[tuple[str, str, str]] = dataclasses.field(default_factory=list)

    @property
    def num_skipped(self) -> int:
        return len(self.skipped)

    def summary(self) -> str:
        lines = [f"{self.num_used} episodes used, {self.num_skipped} skipped, "
                 f"{self.num_outside_budget} outside the label budget (of {self.num_records} records)"]
        lines += [f"  skipped {episode}: {field}: {problem}" for episode, field, problem in self.skipped]
        return "\n".join(lines)


@dataclasses.dataclass
class EpisodeTable:
    """The usable episodes of a split, in tfds order.

    ``record_index[i]`` is the position in ``EpisodeSource``; ``num_steps``, ``episode_ids``,
    ``instructions``, ``tasks`` are per usable episode; ``statistics`` is state/action mean/std/min/max
    over these episodes (used when the dataset ships no statistics file).
    """

    record_index: np.ndarray       # int64 [E]
    num_steps: np.ndarray          # int64 [E]
    episode_ids: list[str]
    instructions: list[str]
    tasks: list[str]
    statistics: dict
    report: ScanReport


def _text(value) -> str:
    value = np.asarray(value).reshape(-1)
    return value[0].decode("utf-8") if value.size else ""


def check_episode(parsed: dict, spec: DatasetSpec, cameras: Sequence[str], episode_id: str, *, min_steps: int,
                  image_shapes: dict) -> int:
    """Checks one parsed episode (numpy values keyed by dataset key); returns its length.

    ``image_shapes``: camera -> declared ``(h, w)``; a camera without a declared size must
    keep the size of its first frame throughout the episode (the frames are stacked).
    """
    action = parsed[spec.action_key]
    num_steps = int(action.shape[0])
    if num_steps < min_steps:
        raise EpisodeError(episode_id, "steps", f"has {num_steps} steps, fewer than the {min_steps} the "
                           "window needs")
    fields = {spec.action_key: action}
    if spec.state_key is not None:
        fields[spec.state_key] = parsed[spec.state_key]
    for key, values in fields.items():
        if values.shape[0] != num_steps:
            raise EpisodeError(episode_id, key, f"has {values.shape[0]} steps, {spec.action_key} has {num_steps}")
        check_finite(episode_id, key, values)
    if spec.instruction_key is not None and not _text(parsed[spec.instruction_key]).strip():
        raise EpisodeError(episode_id, spec.instruction_key, "is empty")
    if spec.label_keys:
        labels = {name: np.asarray(parsed[key]) for name, key in spec.label_keys.items()}
        for name, values in labels.items():
            if values.shape[0] != num_steps:
                raise EpisodeError(episode_id, spec.label_keys[name], f"has {values.shape[0]} steps, expected "
                                   f"{num_steps}")
        mask = labels.get(schema.LABEL_MASK_KEY, np.ones(num_steps, bool))
        zeros = np.zeros(num_steps, np.int64)
        check_labels(episode_id, labels.get("phase", zeros), labels.get("failure", zeros),
                     labels.get("completion", zeros), mask)
    for camera in cameras:
        key = spec.image_keys[camera]
        frames = parsed[key]
        if frames.shape[0] != num_steps:
            raise EpisodeError(episode_id, key, f"camera {camera!r} has {frames.shape[0]} frames for "
                               f"{num_steps} steps (missing camera or frames)")
        for step, encoded in enumerate(frames):
            if not encoded:
                raise EpisodeError(episode_id, key, f"camera {camera!r} has no image at step {step}")
            try:
                width, height = Image.open(io.BytesIO(encoded)).size
            except Exception as error:  # PIL raises several types for undecodable headers
                raise EpisodeError(episode_id, key, f"undecodable image at step {step}: {error}") from None
            expected = image_shapes.get(camera)
            if expected is None:
                image_shapes[camera] = expected = (height, width)
            if (height, width) != expected:
                raise EpisodeError(episode_id, key, f"image at step {step} is {height}x{width}, expected "
                                   f"{expected[0]}x{expected[1]}")
    return num_steps


def scan_split(
    source: EpisodeSource,
    spec: DatasetSpec,
    cameras: Sequence[str],
    *,
    min_steps: int,
    budget: Iterable[str] | None = None,
    skip_bad_episodes: bool = False,
) -> EpisodeTable:
    """Reads and checks every episode once; see the module docstring.

    Raises:
      EpisodeError: the first bad episode, unless ``skip_bad_episodes``.
      ValueError: budget ids that are not in the split, or no usable episode.
    """
    report = ScanReport(num_records=len(source) + len(source.problems))
    for position, problem in source.problems:
        if not skip_bad_episodes:
            raise EpisodeError(position, "record", problem)
        report.skipped.append((position, "record", problem))
    budget = None if budget is None else set(budget)
    found_in_budget = set()
    declared_shapes = {c: declared_image_shape(source, spec, c) for c in cameras}
    declared_shapes = {c: s for c, s in declared_shapes.items() if s is not None}
    subset = parse_spec(spec, source.example_spec, cameras)
    state_dim = None if spec.state_key is None else int(subset[spec.state_key].shape[0])
    action_dim = int(subset[spec.action_key].shape[0])
    state_stats = RunningStatistics(state_dim) if state_dim else None
    action_stats = RunningStatistics(action_dim)
    record_index, num_steps, episode_ids, instructions, tasks, seen_ids = [], [], [], [], [], set()
    for index in tqdm(range(len(source)), desc=f"scan {source.split}", leave=False, mininterval=2.0):
        episode_id = f"{source.split}[{index}]"
        try:
            parsed = tf.io.parse_single_example(source.read(index), subset)
            parsed = {key: value.numpy() for key, value in parsed.items()}
            if spec.episode_id_key is not None:
                episode_id = _text(parsed[spec.episode_id_key]) or episode_id
            else:
                episode_id = f"{source.split}_{index:06d}"
            if budget is not None and episode_id not in budget:
                report.num_outside_budget += 1
                continue
            found_in_budget.add(episode_id)
            length = check_episode(parsed, spec, cameras, episode_id, min_steps=min_steps,
                                   image_shapes=dict(declared_shapes))
        except tf.errors.InvalidArgumentError as error:
            problem = EpisodeError(episode_id, "record", f"cannot be parsed: {error.message.splitlines()[0]}")
            if not skip_bad_episodes:
                raise problem from None
            report.skipped.append((episode_id, "record", problem.problem))
            continue
        except EpisodeError as error:
            if not skip_bad_episodes:
                raise
            report.skipped.append((error.episode_id, error.field, error.problem))
            continue
        if episode_id in seen_ids:
            raise EpisodeError(episode_id, spec.episode_id_key or "episode_id", "duplicate episode id in the split")
        seen_ids.add(episode_id)
        record_index.append(index)
        num_steps.append(length)
        episode_ids.append(episode_id)
        instructions.append(_text(parsed[spec.instruction_key]) if spec.instruction_key else spec.instruction)
        tasks.append(_text(parsed[spec.task_key]) if spec.task_key else instructions[-1])
        if state_stats is not None:
            state_stats.update(parsed[spec.state_key])
        action_stats.update(parsed[spec.action_key])
    if budget is not None:
        unknown = sorted(budget - found_in_budget - {e for e, _, _ in report.skipped})
        if unknown:
            raise ValueError(f"label budget lists {len(unknown)} episodes not in split {source.split!r} of "
                             f"{source.dataset_dir}: {unknown[:5]}")
    report.num_used = len(episode_ids)
    if report.skipped:
        logging.warning("%s/%s: %s", source.dataset_dir, source.split, report.summary())
    if not episode_ids:
        raise ValueError(f"no usable episodes in split {source.split!r} of {source.dataset_dir}\n{report.summary()}")
    statistics = {"action": action_stats.as_dict()}
    if state_stats is not None:
        statistics["state"] = state_stats.as_dict()
    return EpisodeTable(np.asarray(record_index, np.int64), np.asarray(num_steps, np.int64), episode_ids,
                        instructions, tasks, statistics, report)
