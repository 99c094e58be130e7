"""tf.data input pipelines of both training stages and of evaluation, as NumPy batches for JAX.

Three iterators, built from a ``DataConfig`` (H = ``window``, D = ``context_delta``, C
cameras, ``(h, w)`` = ``image_size``, B = per-host batch):

``make_pretrain_iterator`` (stage 1, predictive pre-training)::

  context_images uint8 [B, 2, C, h, w, 3]  frames t - D, t
  future_images  uint8 [B, 2, C, h, w, 3]  frames t + tau - D, t + tau
  state          f32   [B, S]              s_t (normalised)
  actions        f32   [B, tau_max, A]     a_t .. a_{t+tau-1} (normalised), 0 past tau
  action_mask    bool  [B, tau_max]        True for the tau valid commands
  tau            int32 [B]                 in [tau_min, tau_max]
  episode_id bytes [B], time int32 [B]

``make_sft_iterator`` (stage 2, Temporal SFT) and ``make_eval_iterator`` (every timestep of
every episode, in order, one pass)::

  frames          uint8 [B, H + D, C, h, w, 3]  timesteps t-H-D+1 .. t (each frame once);
                        window position i (timestep j = t-H+1+i) is frames[:, D + i] and its
                        context pair (j - D, j) is frames[:, i], frames[:, D + i]
  frame_pad_mask  bool  [B, H + D]  False before the episode start (those hold frame 0)
  pad_mask        bool  [B, H]      = frame_pad_mask[:, D:]
  phase, failure, completion int32 [B, H]  labels (0 at padded steps)
  label_mask      bool  [B, H]      labelled & not padded (& valid)
  timestep        int32 [B, H]      j (negative at padded steps)
  instruction, episode_id  bytes [B]
  valid           bool  [B]         False for evaluation padding rows (always True in training)

and in evaluation batches only::

  arm_command     f32   [B, H]      |a_{j-1}| over the arm's action dims (every dim but the last,
                        the gripper), raw: the command behind frame j (``rmjax.evaluation.motion``'s
                        motion gate); +inf at j = 0 and padded steps (no command behind the frame)

With ``config.pairs`` (training only) rows come in pairs of overlapping windows of one
episode: row 2k is window a (ending at t_a), row 2k+1 window b (ending at t_a + s,
1 <= s < H), both with the same augmentation. For ``rmjax.losses.monitor``::

  overlap_partner        int32 [B]       global batch row of the other window of the pair
  overlap_index          int32 [B, H-1]  positions of the shared timesteps in this window
  overlap_partner_index  int32 [B, H-1]  the same timesteps' positions in the partner
  overlap_mask           bool  [B, H-1]  True for real shared, non-padded timesteps; set on
                                         row a only, so each pair counts once

Every iterator has ``get_state()`` (``{"batches_consumed": k}``) and ``set_state`` (resumes
at batch k without reading earlier data), ``report`` (episodes skipped, see
``reader.ScanReport``), ``table`` (the episodes used), ``statistics`` (the state/action
statistics used to normalise; save them with the model), ``num_batches`` (evaluation) and
``frame_cache`` (decoded frames, ``DataConfig.frame_cache_mb``: each frame is decoded once while
it fits, across the windows that show it and across ``set_state``, e.g. every validation pass).
``global_batch`` turns a host batch into global ``jax.Array``s for a sharding.

A ``DataConfig.mixture`` reads several datasets as one: their episode tables one after the
other (episode ids ``m<i>/<id>``), each row parsed with its own dataset's spec and normalised
with its own statistics (``statistics`` is then ``{dataset_dir: statistics}``), training
epochs weighted by ``sampling.MixturePlan``. ``state_dim`` / ``state_parts`` say the size of
the concatenated state (``check_state_dim`` compares it with a model's).
"""

from __future__ import annotations

import atexit
import functools
import logging
import weakref
from collections.abc import Callable, Iterator

import jax
import numpy as np
import tensorflow as tf

from rmjax.data import schema
from rmjax.data.budgets import load_budget
from rmjax.data.config import DataConfig, DatasetSpec, MixtureMember
from rmjax.data.frame_cache import FrameCache
from rmjax.data.reader import (EpisodeSource, EpisodeTable, ScanReport, index_table, parse_spec, resolve_spec,
                               scan_split, state_dims)
from rmjax.data.sampling import (PRETRAIN_COLUMNS, SFT_COLUMNS, ExamplePlan, MixturePlan, eval_rows, pretrain_epoch,
                                 sft_epoch)
from rmjax.data.statistics import STD_EPS, load_statistics, statistics_path
from rmjax.data.validation import image_hw

# Every open DataIterator, closed at exit: a tf.data iterator still alive when the interpreter
# finalises (its prefetch threads calling back into Python: from_generator, numpy_function)
# hangs the process after the program's last line.
_OPEN_ITERATORS: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_open_iterators() -> None:
    for iterator in list(_OPEN_ITERATORS):
        iterator.close()


class DataIterator:
    """Host-local NumPy batches with a resumable position (the number of batches consumed).

    ``close()`` stops its tf.data threads (also done for every open iterator at exit)."""

    def __init__(self, build: Callable[[int], tf.data.Dataset], postprocess: Callable[[dict], dict], *,
                 context: "_Context", num_batches: int | None, start_batch: int = 0):
        self._build = build
        self._postprocess = postprocess
        self.report = context.table.report
        self.table = context.table
        self.statistics = context.statistics  # state/action statistics used to normalise (save with the model)
        self.indexed = context.indexed  # started from episode indexes (no scan)
        self.frame_cache = context.frame_cache  # decoded frames kept across batches and set_state
        self.state_parts = context.state_parts  # [(state key, size)] in concatenation order
        self.state_dim = sum(dim for _, dim in self.state_parts) if self.state_parts else None
        self.num_batches = num_batches
        self.set_state({"batches_consumed": start_batch})

    def get_state(self) -> dict:
        return {"batches_consumed": self._consumed}

    def set_state(self, state: dict) -> None:
        """Continues at batch ``state["batches_consumed"]`` of the uninterrupted stream."""
        self._consumed = int(state["batches_consumed"])
        self._numpy = iter(self._build(self._consumed).as_numpy_iterator())
        _OPEN_ITERATORS.add(self)

    def close(self) -> None:
        """Drops the tf.data iterator (cancelling its reads); ``set_state`` opens a new one."""
        self._numpy = None
        _OPEN_ITERATORS.discard(self)

    def __iter__(self) -> Iterator[dict]:
        return self

    def __next__(self) -> dict:
        if self._numpy is None:
            raise ValueError("this DataIterator is closed: set_state(...) reopens it")
        batch = next(self._numpy)
        self._consumed += 1
        return self._postprocess(batch)


def global_batch(batch: dict, sharding: jax.sharding.Sharding) -> dict:
    """Host batch -> global ``jax.Array``s along the batch axis (byte strings stay NumPy).

    ``sharding``: e.g. ``NamedSharding(mesh, PartitionSpec(("data", "fsdp")))``; each host
    passes its own rows (``jax.make_array_from_process_local_data``).
    """
    return {key: value if value.dtype.kind in "SOU" else jax.make_array_from_process_local_data(sharding, value)
            for key, value in batch.items()}


# --------------------------------------------------------------------------------------------
# Shared set-up: scan, statistics, record reading.


class _Member:
    """One dataset of a pipeline, computed once: source, spec, usable episodes, statistics."""

    def __init__(self, config: DataConfig, member: MixtureMember, cameras: tuple[str, ...], *, min_steps: int,
                 need_state: bool, need_labels: bool):
        self.config = config
        self.dataset_dir = member.dataset_dir
        self.source = EpisodeSource(member.dataset_dir, config.split)
        self.spec: DatasetSpec = resolve_spec(member.spec, config.cameras, self.source)
        if need_labels and not self.spec.labelled:
            raise ValueError(f"{member.dataset_dir} split {config.split!r} has no labels (phase/failure/completion); "
                             "Temporal SFT and evaluation need a labelled dataset")
        if need_state and self.spec.state_key is None:
            raise ValueError(f"pre-training needs robot state: the DatasetSpec of {member.dataset_dir} has "
                             "state_key=None")
        budget_name = config.label_budget if member.label_budget is None else member.label_budget
        budget = None if budget_name is None else load_budget(member.dataset_dir, budget_name)
        if self.source.index is not None and not config.verify_episodes:
            self.table = index_table(self.source, self.spec, min_steps=min_steps, budget=budget,
                                     skip_bad_episodes=config.skip_bad_episodes)
        else:
            self.table = scan_split(self.source, self.spec, cameras, min_steps=min_steps, budget=budget,
                                    skip_bad_episodes=config.skip_bad_episodes)
        self.image_keys = [self.spec.image_keys[camera] for camera in cameras]
        self.parse = {key: value for key, value in
                      parse_spec(self.spec, self.source.example_spec, cameras, with_text=False).items()
                      if key not in self.image_keys}
        self.state_parts = list(zip(self.spec.state_keys, state_dims(self.spec, self.source.example_spec)))
        self.action_dim = int(np.prod(self.source.example_spec[self.spec.action_key].shape))
        self.statistics = self._statistics()

    def _statistics(self) -> dict:
        if statistics_path(self.dataset_dir).exists():
            return load_statistics(self.dataset_dir)
        logging.info("%s has no %s: normalising with statistics of the split", self.dataset_dir,
                     schema.STATISTICS_FILE)
        return self.table.statistics

    def normaliser(self, key: str) -> Callable[[tf.Tensor], tf.Tensor]:
        if not self.config.normalize:
            return lambda values: values
        stats = self.statistics[key]
        mean = tf.constant(stats["mean"], tf.float32)
        std = tf.constant(np.maximum(np.asarray(stats["std"], np.float32), STD_EPS))
        return lambda values: (values - mean) / std

    def state(self, parsed: dict) -> tf.Tensor:
        """``[T, S]`` float32: the spec's state keys side by side, in order."""
        num_steps = tf.shape(parsed[self.spec.action_key])[0]
        return tf.concat([tf.reshape(tf.cast(parsed[key], tf.float32), [num_steps, -1])
                          for key in self.spec.state_keys], axis=1)


def _mixture_table(members: list[_Member]) -> EpisodeTable:
    """The members' episode tables one after the other (episode ids prefixed ``m<i>/``)."""
    tables = [member.table for member in members]
    report = ScanReport(num_records=sum(t.report.num_records for t in tables),
                        num_used=sum(t.report.num_used for t in tables),
                        num_outside_budget=sum(t.report.num_outside_budget for t in tables),
                        skipped=[entry for t in tables for entry in t.report.skipped])
    return EpisodeTable(np.concatenate([t.record_index for t in tables]), np.concatenate([t.num_steps for t in tables]),
                        [f"m{i}/{e}" for i, t in enumerate(tables) for e in t.episode_ids],
                        [text for t in tables for text in t.instructions], [text for t in tables for text in t.tasks],
                        {}, report)


class _Context:
    """Everything a pipeline needs that is computed once: its members (one per dataset), the
    episode table over all of them (member i's episodes at ``offsets[i]:offsets[i + 1]``)."""

    def __init__(self, config: DataConfig, *, min_steps: int, need_state: bool, need_labels: bool):
        if not config.members:
            raise ValueError("DataConfig names no dataset: set dataset_dir (or a mixture)")
        self.config = config
        self.cameras = config.camera_names
        self.members = [_Member(config, member, self.cameras, min_steps=min_steps, need_state=need_state,
                                need_labels=need_labels) for member in config.members]
        self.weights = [member.weight for member in config.members]
        self.offsets = np.cumsum([0] + [len(member.table.num_steps) for member in self.members])
        if need_state:
            _check_same_sizes(self.members)
        first = self.members[0]
        self.table = first.table if len(self.members) == 1 else _mixture_table(self.members)
        # statistics used to normalise: the one dataset's, or {dataset_dir: statistics} of a mixture
        self.statistics = first.statistics if len(self.members) == 1 else {
            member.dataset_dir: member.statistics for member in self.members}
        self.state_parts = first.state_parts
        self.indexed = all(member.source.index is not None for member in self.members)
        self.image_size = image_hw(config.image_size)
        self.frame_cache = FrameCache(config.frame_cache_mb * 2**20)
        self.episode_ids = tf.constant(self.table.episode_ids)
        self.instructions = tf.constant(self.table.instructions)

    def member_of(self, episode: int) -> tuple[int, int]:
        """(member index, its own episode index) of a table episode."""
        index = int(np.searchsorted(self.offsets, episode, side="right")) - 1
        return index, episode - int(self.offsets[index])

    def read(self, row: np.ndarray, frame_times: Callable[[np.ndarray], np.ndarray]) -> list[np.ndarray]:
        """One plan row -> [serialized Example of the non-image features] + ``_FRAME_PARTS`` per
        camera: the frames ``frame_cache`` holds, at the timesteps that show them in order (uint8
        ``[K, h, w, 3]``, or ``[0, 0, 0, 3]``), the encoded frames of the other steps (``[M]``
        bytes, each step once) and those steps (int64 ``[M]``, to cache them once decoded:
        ``store``), and for each of the N timesteps the position of its frame in the cached
        frames followed by the decoded ones (int32 ``[N]``; ``arange(N)`` when all are cached).

        ``frame_times(row)``: the N timesteps the example shows (clamped into the episode here).
        """
        member_index, episode = self.member_of(int(row[0]))  # column 0 is the episode in every plan
        member = self.members[member_index]
        times = np.clip(frame_times(row), 0, int(member.table.num_steps[episode]) - 1)
        where = f"{member.dataset_dir} split {self.config.split!r} episode {member.table.episode_ids[episode]!r}"
        parts = [self._cached(member_index, episode, camera, times, f"{where} {image_key}")
                 for camera, image_key in enumerate(member.image_keys)]
        wanted = {image_key: to_decode for image_key, (_, _, to_decode) in zip(member.image_keys, parts)
                  if len(to_decode)}
        serialized, images = member.source.read_parts(int(member.table.record_index[episode]), list(member.parse),
                                                      wanted)
        encoded = dict(zip(wanted, images))
        out = [np.asarray(serialized, object)]
        for image_key, (cached, position, to_decode) in zip(member.image_keys, parts):
            frames = encoded.get(image_key, [])
            for t, image in zip(to_decode, frames):
                _check_image_header(image, f"{where} {image_key}[{t}]")
            out += [cached, np.asarray(frames, object), to_decode, position]
        return out

    def _cached(self, member_index: int, episode: int, camera: int, times: np.ndarray, where: str
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One camera's part of ``read``: (cached frames in time order ``[K, h, w, 3]``, position
        of each timestep's frame int32 ``[N]``, the steps to decode int64 ``[M]``)."""
        steps = np.unique(times).tolist()
        found = dict(zip(steps, self.frame_cache.get([(member_index, episode, camera, t) for t in steps])))
        cached = [found[t] for t in times.tolist() if found[t] is not None]
        if len({frame.shape for frame in cached}) > 1:
            raise ValueError(f"{where}: frames of {sorted({frame.shape for frame in cached})}; one camera's frames "
                             "must share one size")
        to_decode = np.array([t for t in steps if found[t] is None], np.int64)
        hit = np.array([found[t] is not None for t in times.tolist()])
        position = np.where(hit, np.cumsum(hit) - 1, len(cached) + np.searchsorted(to_decode, times))
        return (np.stack(cached) if cached else np.zeros((0, 0, 0, 3), np.uint8)), position.astype(np.int32), to_decode

    def store(self, row: np.ndarray, decoded: list[np.ndarray]) -> np.ndarray:
        """Keeps a row's newly decoded frames in ``frame_cache``; ``decoded``: per camera its
        steps (int64 ``[M]``) and frames (uint8 ``[M, h, w, 3]``), as ``read`` asked for them."""
        member_index, episode = self.member_of(int(row[0]))
        for camera in range(len(self.cameras)):
            steps, frames = decoded[2 * camera], decoded[2 * camera + 1]
            for t, frame in zip(steps, frames):  # a copy: not a view into TensorFlow's buffer
                self.frame_cache.put((member_index, episode, camera, int(t)), frame.copy())
        return np.asarray(True)

    def per_member(self, make_example: Callable[[_Member], Callable]) -> Callable:
        """``example(serialized, frames, row)`` that parses each row with its own member's
        ``make_example(member)`` (a ``tf.switch_case`` on the row's episode for a mixture)."""
        examples = [make_example(member) for member in self.members]
        if len(examples) == 1:
            return examples[0]
        bounds = tf.constant(self.offsets[1:-1], tf.int64)

        def example(serialized, frames, row):
            index = tf.cast(tf.searchsorted(bounds, row[:1], side="right")[0], tf.int32)
            return tf.switch_case(index, [functools.partial(fn, serialized, frames, row) for fn in examples])

        return example

    def epoch_fn(self, member_epoch: Callable[[_Member, int], np.ndarray], *, aug_column: int, shuffle: bool,
                 unit: int = 1) -> Callable[[int], np.ndarray]:
        """``epoch -> rows`` of the table: ``member_epoch(member, epoch)`` itself for one dataset,
        else ``sampling.MixturePlan``'s weighted epochs of the members'."""
        if len(self.members) == 1:
            return lambda epoch: member_epoch(self.members[0], epoch)
        return MixturePlan([functools.partial(member_epoch, member) for member in self.members], self.weights,
                           self.offsets[:-1], seed=self.config.seed, shuffle=shuffle, aug_column=aug_column,
                           unit=unit).epoch

    def dataset(self, plan: ExamplePlan, start_batch: int, num_columns: int, num_frames: int,
                frame_times: Callable[[np.ndarray], np.ndarray], example_fn) -> tf.data.Dataset:
        """Plan rows from ``start_batch`` on -> parallel reads (decoding the frames not cached) ->
        parallel parsing and resizing -> batches."""
        rows = tf.data.Dataset.from_generator(lambda: plan.host_rows(start_batch),
                                              output_signature=tf.TensorSpec([num_columns], tf.int64))

        num_cameras = len(self.cameras)
        frame_types = [tf.uint8, tf.string, tf.int64, tf.int32]   # read's _FRAME_PARTS of one camera

        def read(row):
            read_out = tf.numpy_function(lambda r: self.read(r, frame_times), [row],
                                         [tf.string] + frame_types * num_cameras, stateful=False)
            parts = [read_out[1 + _FRAME_PARTS * camera: 1 + _FRAME_PARTS * (camera + 1)]
                     for camera in range(num_cameras)]
            decoded = [_decode_images(encoded) for _, encoded, _, _ in parts]
            stored = tf.numpy_function(lambda r, *new: self.store(r, new),
                                       [row] + [x for (_, _, steps, _), frames in zip(parts, decoded)
                                                for x in (steps, frames)], tf.bool, stateful=True)
            with tf.control_dependencies([stored]):
                frames = tuple(tf.ensure_shape(_in_order(cached, new, position), [num_frames, None, None, 3])
                               for (cached, _, _, position), new in zip(parts, decoded))
            return tf.ensure_shape(read_out[0], []), frames, row

        dataset = rows.map(read, num_parallel_calls=self.config.num_parallel_reads, deterministic=True)
        dataset = dataset.map(example_fn, num_parallel_calls=self.config.num_parallel_calls, deterministic=True)
        dataset = dataset.batch(plan.local_batch_size, drop_remainder=True)
        options = tf.data.Options()
        options.experimental_optimization.map_parallelization = True
        options.threading.private_threadpool_size = (max(1, self.config.num_parallel_reads)
                                                     + max(1, self.config.num_parallel_calls))
        # Every parallelism and buffer size above is explicit, so autotuning has nothing to tune,
        # and its model thread sleeps between rounds with a backoff that reaches ~41-60 s: tearing
        # an iterator down (the end of an evaluation pass, each validation's reopen) waits for it
        # to wake, stalls of up to a minute measured at random.
        options.autotune.enabled = False
        return dataset.with_options(options).prefetch(self.config.prefetch)

    def frames(self, decoded: tuple[tf.Tensor, ...], aug_seed: tf.Tensor, augment: bool) -> tf.Tensor:
        """Decoded frames per camera (uint8 ``[N, h0, w0, 3]`` each, from ``dataset``'s read) -> uint8
        ``[N, C, h, w, 3]`` at the pipeline's image size."""
        return tf.stack([_resize_and_augment(frames, self.image_size, aug_seed, augment, self.config)
                         for frames in decoded], axis=1)


def _check_same_sizes(members: list[_Member]) -> None:
    """The members of a mixture give the same state and action sizes (else a ValueError naming them)."""
    sizes = {member.dataset_dir: (sum(dim for _, dim in member.state_parts), member.action_dim) for member in members}
    if len(set(sizes.values())) > 1:
        raise ValueError("DataConfig.mixture: the datasets give different (state, action) sizes: "
                         + ", ".join(f"{name}: {size}" for name, size in sizes.items()))


def check_state_dim(iterator: "DataIterator", expected: int, field: str) -> None:
    """Raises a ValueError naming the state keys and their sizes when the data's concatenated
    state is not ``expected`` long (``field``: the config field that sets it)."""
    if iterator.state_dim != int(expected):
        parts = " + ".join(f"{key} ({dim})" for key, dim in iterator.state_parts) or "no state keys"
        raise ValueError(f"the data's state has {iterator.state_dim} dimensions ({parts}, concatenated in the "
                         f"spec's order) but {field}={expected}: set --{field}={iterator.state_dim}")


_FRAME_PARTS = 4  # what _Context.read gives per camera: cached, encoded, their steps, positions
# The formats tf.io.decode_image reads, by their first bytes.
_IMAGE_SIGNATURES = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"GIF87a", b"GIF89a", b"BM")


def _check_image_header(encoded: bytes, where: str) -> None:
    """A ValueError naming the frame (``where``) for bytes that are not a PNG/JPEG/GIF/BMP
    (else the decoder's error would name no episode)."""
    if not encoded.startswith(_IMAGE_SIGNATURES):
        raise ValueError(f"{where}: the stored bytes are not an image (they start {encoded[:8]!r}, no PNG, JPEG, "
                         "GIF or BMP signature)")


def _decode_images(encoded: tf.Tensor) -> tf.Tensor:
    """Encoded frames ``[M]`` -> uint8 ``[M, h, w, 3]`` (``[0, 0, 0, 3]`` for M = 0)."""
    def decode():
        return tf.map_fn(lambda image: tf.io.decode_image(image, channels=3, expand_animations=False), encoded,
                         fn_output_signature=tf.TensorSpec([None, None, 3], tf.uint8))

    return tf.cond(tf.size(encoded) > 0, decode, lambda: tf.zeros([0, 0, 0, 3], tf.uint8))


def _in_order(cached: tf.Tensor, decoded: tf.Tensor, position: tf.Tensor) -> tf.Tensor:
    """``[N, h, w, 3]``: frame ``position[i]`` of the cached frames followed by the decoded ones
    (either may be empty, ``[0, 0, 0, 3]``); the cached frames as they are when nothing was
    decoded (they are then in time order)."""
    num_cached, num_decoded = tf.shape(cached)[0], tf.shape(decoded)[0]

    def gathered():
        every = tf.cond(num_cached > 0, lambda: tf.concat([cached, decoded], axis=0), lambda: decoded)
        return tf.gather(every, position)

    return tf.cond(num_decoded > 0, gathered, lambda: cached)


def _resize_and_augment(frames: tf.Tensor, size: tuple[int, int], seed: tf.Tensor, augment: bool,
                        config: DataConfig) -> tf.Tensor:
    """``frames uint8 [N, h0, w0, 3] -> [N, h, w, 3]``: one crop/brightness for all N frames."""
    if augment:
        shape = tf.shape(frames)
        crop_h = tf.cast(tf.round(tf.cast(shape[1], tf.float32) * config.crop_scale), tf.int32)
        crop_w = tf.cast(tf.round(tf.cast(shape[2], tf.float32) * config.crop_scale), tf.int32)
        uniform = tf.random.stateless_uniform([3], seed=seed)
        top = tf.cast(uniform[0] * tf.cast(shape[1] - crop_h + 1, tf.float32), tf.int32)
        left = tf.cast(uniform[1] * tf.cast(shape[2] - crop_w + 1, tf.float32), tf.int32)
        frames = frames[:, top:top + crop_h, left:left + crop_w]
        resized = _resize(frames, size) + (2.0 * uniform[2] - 1.0) * config.brightness * 255.0
        return tf.cast(tf.round(tf.clip_by_value(resized, 0.0, 255.0)), tf.uint8)
    return resize_frames(frames, size)


def resize_frames(frames: tf.Tensor, size: tuple[int, int]) -> tf.Tensor:
    """``frames uint8 [N, h0, w0, 3] -> [N, h, w, 3]``, the pipeline's resize without augmentation
    (``rmjax.serve`` resizes camera frames with it)."""
    shape = tf.shape(frames)
    same = tf.logical_and(tf.equal(shape[1], size[0]), tf.equal(shape[2], size[1]))
    frames = tf.cond(same, lambda: frames,
                     lambda: tf.cast(tf.round(tf.clip_by_value(_resize(frames, size), 0.0, 255.0)), tf.uint8))
    return tf.ensure_shape(frames, [None, size[0], size[1], 3])


def _resize(frames: tf.Tensor, size: tuple[int, int]) -> tf.Tensor:
    """Bilinear resize to ``size`` (float32); antialiased only when it shrinks by > 1.25x
    (antialiasing costs ~3x and changes nothing when enlarging)."""
    shape = tf.shape(frames)
    shrinks = tf.logical_or(4 * shape[1] > 5 * size[0], 4 * shape[2] > 5 * size[1])
    return tf.cond(shrinks, lambda: tf.image.resize(frames, size, antialias=True),
                   lambda: tf.image.resize(frames, size))


def _host(process_index, process_count):
    return (jax.process_index() if process_index is None else process_index,
            jax.process_count() if process_count is None else process_count)


# --------------------------------------------------------------------------------------------
# Stage 2 and evaluation: causal windows.


def arm_command(actions: tf.Tensor, times: tf.Tensor) -> tf.Tensor:
    """f32 [H]: |a_{j-1}| over every action dim but the last (the gripper) for each timestep j of
    ``times`` [H] (int64) of an episode's raw ``actions`` [T, A]; +inf at j <= 0."""
    arm = tf.cast(actions[:, :-1], tf.float32)
    previous = tf.gather(arm, tf.clip_by_value(times - 1, 0, tf.shape(arm, out_type=tf.int64)[0] - 1))
    return tf.where(times > 0, tf.norm(previous, axis=-1), tf.constant(np.inf, tf.float32))


def _window_example_fn(context: _Context, member: _Member, *, augment: bool, pairs: bool, evaluation: bool):
    config, spec = context.config, member.spec
    window, delta = config.window, config.context_delta
    column = {name: index for index, name in enumerate(SFT_COLUMNS)}
    num_overlap = window - 1

    def example(serialized, frames, row):
        parsed = tf.io.parse_single_example(serialized, member.parse)
        end = row[column["end"]]
        times = end - (window + delta) + 1 + tf.range(window + delta, dtype=tf.int64)   # [H + D]
        frame_pad_mask = times >= 0
        seed = tf.stack([tf.constant(config.seed, tf.int64), row[column["aug_id"]]])
        window_times = times[delta:]                                                      # [H]
        pad_mask = frame_pad_mask[delta:]
        num_steps = tf.shape(parsed[spec.action_key], out_type=tf.int64)[0]
        label_index = tf.clip_by_value(window_times, 0, num_steps - 1)
        out = {
            "frames": context.frames(frames, seed, augment),
            "frame_pad_mask": frame_pad_mask,
            "pad_mask": pad_mask,
            "timestep": tf.cast(window_times, tf.int32),
            "episode_id": tf.gather(context.episode_ids, row[column["episode"]]),
            "instruction": tf.gather(context.instructions, row[column["episode"]]),
            "valid": tf.cast(row[column["valid"]], tf.bool),
        }
        labels = {name: tf.gather(parsed[key], label_index) for name, key in spec.label_keys.items()}
        for name in schema.LABEL_KEYS:
            values = tf.cast(labels.get(name, tf.zeros_like(window_times)), tf.int32)
            out[name] = tf.where(pad_mask, values, 0)
        labelled = tf.cast(labels.get(schema.LABEL_MASK_KEY, tf.ones_like(window_times)), tf.bool)
        out["label_mask"] = labelled & pad_mask & out["valid"]
        if evaluation:
            out["arm_command"] = arm_command(parsed[spec.action_key], window_times)
        if pairs:
            shift = tf.abs(row[column["partner_end"]] - end)           # s
            k = tf.range(num_overlap, dtype=tf.int64)
            is_a = tf.equal(row[column["role"]], 0)
            zero = tf.zeros_like(shift)
            own_offset = tf.where(is_a, shift, zero)                    # a sees the shared steps from s on
            partner_offset = tf.where(is_a, zero, shift)
            shared = k < window - shift
            own_index = tf.where(shared, own_offset + k, zero)
            out["overlap_index"] = tf.cast(own_index, tf.int32)
            out["overlap_partner_index"] = tf.cast(tf.where(shared, partner_offset + k, zero), tf.int32)
            real = tf.logical_and(shared, tf.gather(pad_mask, own_index))
            out["overlap_mask"] = tf.logical_and(real, is_a)
        return out

    return example


def _window_iterator(config: DataConfig, *, evaluation: bool, start_batch: int, process_index, process_count):
    process_index, process_count = _host(process_index, process_count)
    context = _Context(config, min_steps=config.window, need_state=False, need_labels=True)
    pairs = config.pairs and not evaluation
    if evaluation:  # one ordered pass over every member's episodes, one member after the other
        rows = eval_rows(context.table.num_steps)

        def epoch_fn(epoch):
            del epoch
            return rows
    else:

        def member_epoch(member, epoch):
            return sft_epoch(member.table.num_steps, window=config.window, seed=config.seed, epoch=epoch,
                             shuffle=config.shuffle, pairs=pairs)

        epoch_fn = context.epoch_fn(member_epoch, aug_column=SFT_COLUMNS.index("aug_id"), shuffle=config.shuffle,
                                    unit=2 if pairs else 1)

    plan = ExamplePlan(epoch_fn, batch_size=config.batch_size, process_index=process_index,
                       process_count=process_count, repeat=not evaluation, pair_rows=pairs)
    example_fn = context.per_member(functools.partial(_window_example_fn, context, augment=config.augment
                                                      and not evaluation, pairs=pairs, evaluation=evaluation))
    row_offset = process_index * plan.local_batch_size

    def postprocess(batch):
        if pairs:
            batch["overlap_partner"] = (row_offset + (np.arange(plan.local_batch_size) ^ 1)).astype(np.int32)
        return batch

    end = SFT_COLUMNS.index("end")

    def frame_times(row):  # timesteps t-H-D+1 .. t
        return row[end] - (config.window + config.context_delta) + 1 + np.arange(config.window + config.context_delta)

    return DataIterator(lambda k: context.dataset(plan, k, len(SFT_COLUMNS), config.window + config.context_delta,
                                                  frame_times, example_fn),
                        postprocess, context=context, num_batches=plan.num_batches, start_batch=start_batch)


def make_sft_iterator(config: DataConfig, *, start_batch: int = 0, process_index: int | None = None,
                      process_count: int | None = None) -> DataIterator:
    """Infinite Temporal SFT batches (layout in the module docstring)."""
    return _window_iterator(config, evaluation=False, start_batch=start_batch, process_index=process_index,
                            process_count=process_count)


def make_eval_iterator(config: DataConfig, *, start_batch: int = 0, process_index: int | None = None,
                       process_count: int | None = None) -> DataIterator:
    """One ordered pass over every timestep of every episode (windows ending at each t).

    The last batch is padded with ``valid = False`` rows; no shuffling, pairs or augmentation.
    """
    return _window_iterator(config, evaluation=True, start_batch=start_batch, process_index=process_index,
                            process_count=process_count)


# --------------------------------------------------------------------------------------------
# Stage 1: predictive pre-training examples.


def _pretrain_example_fn(context: _Context, member: _Member):
    config, spec = context.config, member.spec
    tau_max = config.tau_max
    column = {name: index for index, name in enumerate(PRETRAIN_COLUMNS)}
    normalise_state, normalise_action = member.normaliser("state"), member.normaliser("action")

    def example(serialized, frames, row):
        parsed = tf.io.parse_single_example(serialized, member.parse)
        time, tau = row[column["time"]], row[column["tau"]]
        seed = tf.stack([tf.constant(config.seed, tf.int64), row[column["aug_id"]]])
        frames = context.frames(frames, seed, config.augment)                         # [4, C, h, w, 3]
        actions = parsed[spec.action_key]
        steps = tf.range(tau_max, dtype=tf.int64)
        action_mask = steps < tau
        index = tf.clip_by_value(time + steps, 0, tf.shape(actions, out_type=tf.int64)[0] - 1)
        window_actions = normalise_action(tf.gather(actions, index))
        return {
            "context_images": frames[:2],
            "future_images": frames[2:],
            "state": normalise_state(tf.gather(member.state(parsed), time)),
            "actions": tf.where(action_mask[:, None], window_actions, 0.0),
            "action_mask": action_mask,
            "tau": tf.cast(tau, tf.int32),
            "time": tf.cast(time, tf.int32),
            "episode_id": tf.gather(context.episode_ids, row[column["episode"]]),
        }

    return example


def make_pretrain_iterator(config: DataConfig, *, start_batch: int = 0, process_index: int | None = None,
                           process_count: int | None = None) -> DataIterator:
    """Infinite pre-training batches (layout in the module docstring)."""
    process_index, process_count = _host(process_index, process_count)
    min_steps = config.context_delta + config.tau_min + 1
    context = _Context(config, min_steps=min_steps, need_state=True, need_labels=False)

    def member_epoch(member, epoch):
        return pretrain_epoch(member.table.num_steps, delta=config.context_delta, tau_min=config.tau_min,
                              tau_max=config.tau_max, seed=config.seed, epoch=epoch, shuffle=config.shuffle)

    epoch_fn = context.epoch_fn(member_epoch, aug_column=PRETRAIN_COLUMNS.index("aug_id"), shuffle=config.shuffle)
    plan = ExamplePlan(epoch_fn, batch_size=config.batch_size, process_index=process_index,
                       process_count=process_count, repeat=True)
    example_fn = context.per_member(functools.partial(_pretrain_example_fn, context))
    time, tau = PRETRAIN_COLUMNS.index("time"), PRETRAIN_COLUMNS.index("tau")

    def frame_times(row):  # context pair (t - D, t), future pair (t + tau - D, t + tau)
        t, d = row[time], config.context_delta
        return np.array([t - d, t, t + row[tau] - d, t + row[tau]])

    return DataIterator(lambda k: context.dataset(plan, k, len(PRETRAIN_COLUMNS), 4, frame_times, example_fn),
                        lambda b: b, context=context, num_batches=None, start_batch=start_batch)
