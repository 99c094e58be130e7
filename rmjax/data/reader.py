"""Random access to the episodes of one RLDS split, and the tables the samplers start from.

tfds stores an RLDS split as TFRecord shards of one serialized episode each. ``EpisodeSource``
locates every record (from the split's episode index, ``rmjax.data.index``, or else by
walking the record headers), so the pipelines can read episode ``i`` directly: this is what
makes the example order a pure function of the seed and lets a resumed run skip to batch
``k`` without reading anything before it. ``read_parts`` reads only the features and frames
an example uses (with an index, only their bytes). Every read checks a CRC32C, so a truncated
or corrupt record is caught with the episode named.

Two ways to the ``EpisodeTable`` (what the samplers need) and its ``ScanReport``:

* ``index_table``: from the index alone, without reading any episode (start-up time does not
  grow with the dataset); the writer validated every episode, and ``min_steps`` and the
  label budget are applied here.
* ``scan_split`` (no index, or ``DataConfig.verify_episodes``): reads each episode once
  (images stay encoded), checks it (finite state and action, labels inside the vocabulary, a
  non-empty instruction, every camera present with one frame per step at the declared size,
  at least ``min_steps`` steps), applies the label budget.
"""

from __future__ import annotations

import dataclasses
import io
import logging
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds
from etils import epath
from PIL import Image
from tqdm import tqdm

from rmjax import paths
from rmjax.data import schema
from rmjax.data.config import DatasetSpec, rmjax_spec
from rmjax.data.index import load_index
from rmjax.data.records import CRC_BYTES, RangeReader, example_layout, index_tfrecord, join_entries, masked_crc
from rmjax.data.statistics import RunningStatistics
from rmjax.data.validation import EpisodeError, check_finite, check_labels

class EpisodeSource:
    """The records of one split of an RLDS dataset, readable by index (whole, or only some parts).

    With an episode index (``rmjax.data.index``) nothing but the index's JSON is read to open
    the source; without one, the shards' record headers are walked (and a warning says how to
    build the index).

    Attributes:
      features: the tfds ``FeaturesDict``; ``example_spec`` its flat ``tf.io`` parse spec.
      index: the split's ``EpisodeIndex``, or None.
      problems: ``(position, description)`` for records that could not be located.
    """

    def __init__(self, dataset_dir: str, split: str, *, use_index: bool = True):
        self._reader = RangeReader()
        if not (paths.as_path(dataset_dir, "dataset_dir") / "dataset_info.json").exists():  # a clear unknown-scheme error
            raise FileNotFoundError(f"{dataset_dir} is not a tfds dataset directory (no dataset_info.json)")
        builder = tfds.builder_from_directory(dataset_dir)
        if split not in builder.info.splits:
            raise ValueError(f"split {split!r} is not in {dataset_dir}; it has {sorted(builder.info.splits)}")
        self.dataset_dir = dataset_dir
        self.split = split
        self.features = builder.info.features
        self.example_spec = self.features.tf_example_spec
        instructions = builder.info.splits[split].file_instructions
        self.index = load_index(dataset_dir, split) if use_index else None
        if self.index is not None:
            self._check_index(instructions)
            self._paths = [str(epath.Path(dataset_dir) / name) for name in self.index.shards]
            self._shard = self.index.columns["shard"]
            self._offset = self.index.columns["offset"]
            self._length = self.index.columns["length"]
            self.problems = list(self.index.problems)
            return
        if use_index:
            logging.warning("%s has no episode index for split %r: walking every record header, and examples read "
                            "whole episodes; build the index once with python -m data_pipelines.build_index "
                            "--dataset %s", dataset_dir, split, dataset_dir)
        self._paths = [instruction.filename for instruction in instructions]
        shard, offset, length = [], [], []
        self.problems: list[tuple[str, str]] = []
        for number, instruction in enumerate(instructions):
            records, problem = index_tfrecord(instruction.filename, instruction.examples_in_shard)
            for record in records[instruction.skip: instruction.skip + instruction.take]:
                shard.append(number)
                offset.append(record.offset)
                length.append(record.length)
            if problem is not None:
                self.problems.append((f"{split}[{len(offset)}]", problem))
        self._shard, self._offset, self._length = (np.asarray(v, np.int64) for v in (shard, offset, length))

    def _check_index(self, instructions) -> None:
        names = [epath.Path(i.filename).name for i in instructions]
        counts = [i.examples_in_shard for i in instructions]
        if names != self.index.shards or counts != self.index.shard_records:
            raise ValueError(f"{self.dataset_dir}: the episode index of split {self.split!r} does not match "
                             "dataset_info.json (shards or record counts differ; the dataset was rewritten): "
                             f"rebuild it with python -m data_pipelines.build_index --dataset {self.dataset_dir}")

    def __len__(self) -> int:
        return len(self._offset)

    def _where(self, index: int) -> tuple[str, int, int]:
        return self._paths[int(self._shard[index])], int(self._offset[index]), int(self._length[index])

    def read(self, index: int) -> bytes:
        """The serialized episode ``index``; raises EpisodeError on a CRC mismatch."""
        path, offset, length = self._where(index)
        data = self._reader.read(path, offset, length + CRC_BYTES, f"{self.split}[{index}]")
        data, stored_crc = data[:length], int.from_bytes(data[length:], "little")
        if masked_crc(data) != stored_crc:
            raise EpisodeError(f"{self.split}[{index}]", "record",
                               f"corrupt record (data CRC mismatch) in {path} at byte {offset}")
        return data

    def read_parts(self, index: int, keys: Sequence[str], frames: Mapping[str, np.ndarray]
                   ) -> tuple[bytes, list[list[bytes]]]:
        """Only some of episode ``index``: a serialized ``tf.train.Example`` holding just the
        features ``keys``, and for each image key of ``frames`` its encoded frames at those
        step indices (``[len(frames)][len(steps)]`` bytes).

        With an index, only those bytes are read (CRC-checked each); without, the whole record.
        """
        what = f"{self.split}[{index}]"
        if self.index is None:
            record = self.read(index)
            layout = example_layout(record, frames)
            entries = [record[slice(*layout[key].entry)] for key in keys]
            images = [[record[slice(*layout[key].values[t])] for t in steps] for key, steps in frames.items()]
            return join_entries(entries), images
        rows = self.index.layout_ranges(self._reader, index)
        num_steps = int(self.index.columns["num_steps"][index])
        position = {key: i for i, key in enumerate(self.index.features)}
        ranges = [rows[position[key]] for key in keys]
        for key, steps in frames.items():
            first = len(self.index.features) + self.index.image_keys.index(key) * num_steps
            ranges.extend(rows[first + np.asarray(steps)])
        path, offset, _ = self._where(index)
        pieces = self._reader.read_checked(path, offset, [tuple(int(v) for v in row) for row in ranges], what)
        images, at = [], len(keys)
        for steps in frames.values():
            images.append(pieces[at: at + len(steps)])
            at += len(steps)
        return join_entries(pieces[: len(keys)]), images

    def close(self) -> None:
        self._reader.close()

    def __del__(self):
        self.close()


def resolve_spec(spec: DatasetSpec | None, cameras: Sequence[str] | None, source: EpisodeSource) -> DatasetSpec:
    """The spec to read ``source`` with; checks every key exists (naming the missing ones)."""
    if spec is None:
        if cameras is None:
            raise ValueError("pass `cameras` or a DatasetSpec")
        spec = rmjax_spec(cameras, labelled=f"steps/{schema.LABEL_MASK_KEY}" in source.example_spec)
    keys = {f"image_keys[{c!r}]": key for c, key in spec.image_keys.items()}
    keys.update({"state_key" if isinstance(spec.state_key, str) else f"state_key[{i}]": key
                 for i, key in enumerate(spec.state_keys)})
    keys.update(action_key=spec.action_key, instruction_key=spec.instruction_key,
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
    keys += [k for k in (*spec.state_keys, *text_keys) if k is not None]
    keys += list(spec.label_keys.values())
    return {key: example_spec[key] for key in dict.fromkeys(keys)}


def state_dims(spec: DatasetSpec, example_spec: dict) -> list[int]:
    """Per-step size of each state key (a ``[T]`` key counts 1), in ``spec.state_keys`` order."""
    return [int(np.prod(example_spec[key].shape)) if example_spec[key].shape else 1 for key in spec.state_keys]


def concat_state(parsed: Mapping[str, np.ndarray], spec: DatasetSpec, num_steps: int) -> np.ndarray:
    """``[T, sum S_i]``: the state keys' values side by side (``[T]`` keys become one column)."""
    return np.concatenate([np.reshape(parsed[key], (num_steps, -1)) for key in spec.state_keys], axis=1)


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
    for key in spec.state_keys:
        fields[key] = parsed[key]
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
        _skip_or_raise(report, skip_bad_episodes, EpisodeError(position, "record", problem))
    budget = None if budget is None else set(budget)
    found_in_budget = set()
    declared_shapes = {c: declared_image_shape(source, spec, c) for c in cameras}
    declared_shapes = {c: s for c, s in declared_shapes.items() if s is not None}
    subset = parse_spec(spec, source.example_spec, cameras)
    state_dim = sum(state_dims(spec, subset))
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
            _skip_or_raise(report, skip_bad_episodes, EpisodeError(
                episode_id, "record", f"cannot be parsed: {error.message.splitlines()[0]}"))
            continue
        except EpisodeError as error:
            _skip_or_raise(report, skip_bad_episodes, error)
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
            state_stats.update(concat_state(parsed, spec, length))
        action_stats.update(parsed[spec.action_key])
    _check_budget(budget, found_in_budget, report, source)
    report.num_used = len(episode_ids)
    _log_and_check(report, source)
    statistics = {"action": action_stats.as_dict()}
    if state_stats is not None:
        statistics["state"] = state_stats.as_dict()
    return EpisodeTable(np.asarray(record_index, np.int64), np.asarray(num_steps, np.int64), episode_ids,
                        instructions, tasks, statistics, report)


def index_table(source: EpisodeSource, spec: DatasetSpec, *, min_steps: int, budget: Iterable[str] | None = None,
                skip_bad_episodes: bool = False) -> EpisodeTable:
    """The ``EpisodeTable`` of an indexed source, from its index alone (no episode is read).

    Applies what the index does not know: the spec's keys, ``min_steps`` and the budget. An
    index built for an existing dataset (not ``validated``) is not content-checked: set
    ``DataConfig.verify_episodes`` to scan it. Raises like ``scan_split``.
    """
    index = source.index
    report = ScanReport(num_records=len(source) + len(source.problems))
    for position, problem in source.problems:
        _skip_or_raise(report, skip_bad_episodes, EpisodeError(position, "record", problem))
    if not index.validated:
        logging.info("%s/%s: the episode index was built for an existing dataset; episodes are not "
                     "content-checked (DataConfig.verify_episodes=True scans them)", source.dataset_dir, source.split)
    num_steps = index.columns["num_steps"]
    column = lambda key: index.text[key] if key is not None else None  # noqa: E731
    ids, instructions, tasks = column(spec.episode_id_key), column(spec.instruction_key), column(spec.task_key)
    budget = None if budget is None else set(budget)
    found_in_budget, seen_ids = set(), set()
    record_index, episode_ids, kept_instructions, kept_tasks = [], [], [], []
    for position in range(len(source)):
        episode_id = (ids[position] if ids is not None else "") or f"{source.split}_{position:06d}"
        if budget is not None and episode_id not in budget:
            report.num_outside_budget += 1
            continue
        found_in_budget.add(episode_id)
        instruction = instructions[position] if instructions is not None else spec.instruction
        if num_steps[position] < min_steps:
            _skip_or_raise(report, skip_bad_episodes, EpisodeError(
                episode_id, "steps", f"has {num_steps[position]} steps, fewer than the {min_steps} the window needs"))
            continue
        if not instruction.strip():
            _skip_or_raise(report, skip_bad_episodes, EpisodeError(episode_id, spec.instruction_key, "is empty"))
            continue
        if episode_id in seen_ids:
            raise EpisodeError(episode_id, spec.episode_id_key or "episode_id", "duplicate episode id in the split")
        seen_ids.add(episode_id)
        record_index.append(position)
        episode_ids.append(episode_id)
        kept_instructions.append(instruction)
        kept_tasks.append(tasks[position] if tasks is not None else instruction)
    _check_budget(budget, found_in_budget, report, source)
    report.num_used = len(episode_ids)
    _log_and_check(report, source)
    missing = [key for key in (spec.action_key, *spec.state_keys) if key not in index.statistics]
    if missing:
        raise ValueError(f"{source.dataset_dir}/{source.split}: the episode index has no statistics of {missing} "
                         f"(it has them for float32 step features: {sorted(index.statistics)})")
    statistics = {"action": index.statistics[spec.action_key]}
    if spec.state_keys:  # per-dimension statistics: those of the concatenation are the parts' side by side
        statistics["state"] = {name: [v for key in spec.state_keys for v in index.statistics[key][name]]
                               for name in ("mean", "std", "min", "max")}
    record_index = np.asarray(record_index, np.int64)
    return EpisodeTable(record_index, num_steps[record_index], episode_ids, kept_instructions, kept_tasks, statistics,
                        report)


def _skip_or_raise(report: ScanReport, skip_bad_episodes: bool, error: EpisodeError) -> None:
    if not skip_bad_episodes:
        raise error
    report.skipped.append((error.episode_id, error.field, error.problem))


def _check_budget(budget, found_in_budget, report, source) -> None:
    if budget is not None:
        unknown = sorted(budget - found_in_budget - {e for e, _, _ in report.skipped})
        if unknown:
            raise ValueError(f"label budget lists {len(unknown)} episodes not in split {source.split!r} of "
                             f"{source.dataset_dir}: {unknown[:5]}")


def _log_and_check(report: ScanReport, source: EpisodeSource) -> None:
    if report.skipped:
        logging.warning("%s/%s: %s", source.dataset_dir, source.split, report.summary())
    if not report.num_used:
        raise ValueError(f"no usable episodes in split {source.split!r} of {source.dataset_dir}\n{report.summary()}")
