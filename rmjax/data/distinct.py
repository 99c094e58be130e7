"""The distinct frames of a batch of windows, so that each vision tower encodes each once.

A window's frames ``[B, H + D, ...]`` feed two towers: the VLM's reads the H window frames
``frames[:, D:]``, the frozen stage-1 tower (RoboMonitor's branch) all H + D. Windows of one
batch share frames:

* consecutive windows of an ordered pass (``pipeline.make_eval_iterator``: the window ending at
  t + 1 holds the frames of the one ending at t but its first, plus one) share all but one. A
  batch of B such windows of F frames each holds at most ``B + F - 1`` distinct frames however
  many episodes it spans: a run of k windows of one episode holds at most ``k + F - 1``, and an
  episode's first windows only repeat its frame 0 before the episode start. One static
  capacity, one compiled shape (``ordered=True``);
* the two windows of an overlapping training pair (``sampling.sft_epoch``, shift s in 1..H-1)
  share F - s, so a shuffled batch of B / 2 pairs holds ``B * F / 2 + sum(s)`` or fewer, a
  count that varies from batch to batch (~3/4 of B * F on average): its capacity is the
  smallest rung of a fixed ladder, ``TRAIN_CAPACITY_FRACTIONS`` of B * F, that holds it, else
  every frame; at most three compiled shapes per tower (``ordered=False``).

For each tower the host finds them by content (``distinct_frames``; bytes as dict keys: a hash,
then an exact comparison, so the result never depends on the pipeline's conventions) and the
monitor (``rmjax.models.monitor.MonitorModel.__call__``) encodes those only and gathers their
tokens back::

  window_source  int32 [Uw]        flat index ``row * H + position`` into frames[:, D:] of each
                                   distinct window frame (slots past the distinct ones repeat
                                   the first)
  window_index   int32 [B, H]      the distinct window frame at each (row, position)
  frame_source   int32 [U]         the same over all H + D frames (the branch's; with it only)
  frame_index    int32 [B, H + D]

A tower whose frames fit no smaller capacity than B * F gets no entries (it encodes every
frame). With several processes each deduplicates its own rows; ``process_index`` turns the
indices into the global batch's, whose rows of process p are ``p * B .. (p + 1) * B - 1`` (as
``pipeline``'s ``overlap_partner``). A capacity that varies per batch would differ between
processes, so ``ordered=False`` is for one process (``with_distinct_frames``, what
``launch.monitor`` calls, keeps every frame of a training batch on several).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

WINDOW_FRAME_KEYS = ("window_source", "window_index")   # the VLM tower's frames, frames[:, D:]
BRANCH_FRAME_KEYS = ("frame_source", "frame_index")     # the frozen tower's, all H + D frames
DISTINCT_FRAME_KEYS = WINDOW_FRAME_KEYS + BRANCH_FRAME_KEYS
# Training batches: the capacities, as fractions of every frame of the batch (each rung one more
# compiled shape of the train step; a batch above the last encodes every frame). Few rungs on
# purpose: on the study's pairs (27-59 distinct of 64 window frames, median 45) one compiled shape
# costs as much as 2-3 slots in every step of an 800-step run, and the two towers' rungs multiply.
TRAIN_CAPACITY_FRACTIONS = (3 / 4, 7 / 8)


def ordered_pass_capacity(rows: int, frames_per_row: int, multiple: int = 1) -> int:
    """``rows + frames_per_row - 1`` (the most distinct frames of an ordered pass's batch),
    rounded up to a multiple of ``multiple`` (the batch shards of one process)."""
    if rows < 1 or frames_per_row < 1 or multiple < 1:
        raise ValueError(f"ordered_pass_capacity: rows={rows}, frames_per_row={frames_per_row} and "
                         f"multiple={multiple} must be >= 1")
    return _round_up(rows + frames_per_row - 1, multiple)


def _round_up(count: int, multiple: int) -> int:
    return -(-count // multiple) * multiple


def training_capacities(every_frame: int, multiple: int = 1) -> tuple[int, ...]:
    """The capacities of a training batch of ``every_frame`` frames: ``TRAIN_CAPACITY_FRACTIONS``
    of it rounded up to a multiple of ``multiple``, those below ``every_frame``, ascending."""
    if every_frame < 1 or multiple < 1:
        raise ValueError(f"training_capacities: every_frame={every_frame} and multiple={multiple} must be >= 1")
    rungs = {_round_up(math.ceil(fraction * every_frame), multiple) for fraction in TRAIN_CAPACITY_FRACTIONS}
    return tuple(sorted(rung for rung in rungs if rung < every_frame))


def distinct_frames(frames: np.ndarray, capacity: int, process_index: int = 0
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """``frames [B, F, ...]`` -> ``(source [capacity], index [B, F])`` int32 (module docstring),
    or None when the batch holds more than ``capacity`` distinct frames."""
    if capacity < 1:
        raise ValueError(f"distinct_frames: capacity must be >= 1, got {capacity}")
    found = _find_distinct(frames, capacity)
    return None if found is None else _padded(*found, capacity, process_index)


def _find_distinct(frames: np.ndarray, capacity: int | None) -> tuple[list[int], np.ndarray] | None:
    """The flat position of each distinct frame of ``frames [B, F, ...]`` in order of first
    appearance and the slot of every position ``[B, F]``; None past ``capacity`` of them."""
    frames = np.asarray(frames)
    if frames.ndim < 3:
        raise ValueError(f"distinct_frames: frames must be [B, F, ...] (one image or camera stack per "
                         f"position), got shape {frames.shape}")
    rows, per_row = frames.shape[:2]
    flat = np.ascontiguousarray(frames).reshape(rows * per_row, -1)
    slot_of: dict[bytes, int] = {}
    index = np.empty(rows * per_row, np.int32)
    sources: list[int] = []
    for position in range(rows * per_row):
        slot = slot_of.setdefault(flat[position].tobytes(), len(slot_of))
        if slot == len(sources):
            if slot == capacity:
                return None
            sources.append(position)
        index[position] = slot
    return sources, index.reshape(rows, per_row)


def _padded(sources: list[int], index: np.ndarray, capacity: int, process_index: int
            ) -> tuple[np.ndarray, np.ndarray]:
    """``capacity`` source slots (those past the distinct frames repeat the first), offset to
    the global batch of ``process_index``."""
    source = np.full(capacity, sources[0], np.int32)
    source[:len(sources)] = sources
    return (source + process_index * index.size).astype(np.int32), \
        (index + process_index * capacity).astype(np.int32)


def _tower_inputs(frames: np.ndarray, keys: tuple[str, str], ordered: bool, multiple: int,
                  process_index: int) -> dict[str, np.ndarray]:
    """``keys`` -> (source, index) of one tower's ``frames [B, F, ...]``; {} without a saving."""
    every_frame = frames.shape[0] * frames.shape[1]
    if ordered:
        capacity = ordered_pass_capacity(*frames.shape[:2], multiple)
        found = _find_distinct(frames, capacity)
    else:
        found = _find_distinct(frames, None)
        capacity = next((rung for rung in training_capacities(every_frame, multiple) if rung >= len(found[0])),
                        every_frame)
    if found is None or capacity >= every_frame:
        return {}
    return dict(zip(keys, _padded(*found, capacity, process_index)))


def distinct_inputs(frames: np.ndarray, context_delta: int, use_branch: bool, *, ordered: bool,
                    multiple: int = 1, process_index: int = 0) -> dict[str, np.ndarray]:
    """The distinct-frame entries of a batch's ``frames [B, H + D, ...]`` (module docstring):
    ``window_*`` for the VLM tower and, with ``use_branch``, ``frame_*`` for the frozen one.

    Args:
      context_delta: D, the frames before the window (``frames[:, D:]`` is the window).
      ordered: an ordered pass's batch (its static bound) or a training batch (the smallest of
        ``training_capacities`` that holds its count).
      multiple: capacities are multiples of it (the batch shards of one process).
      process_index: this process's index (global indices; ``ordered`` batches only).
    """
    frames = np.asarray(frames)
    if frames.ndim < 3 or not 0 <= context_delta < frames.shape[1]:
        raise ValueError(f"distinct_inputs: frames must be [B, H + D, ...] with D = {context_delta} < "
                         f"H + D, got shape {frames.shape}")
    if not ordered and process_index:
        raise ValueError("distinct_inputs: ordered=False capacities vary per batch, so they are for one "
                         "process only (process_index must be 0)")
    inputs = _tower_inputs(frames[:, context_delta:], WINDOW_FRAME_KEYS, ordered, multiple, process_index)
    if use_branch:
        inputs.update(_tower_inputs(frames, BRANCH_FRAME_KEYS, ordered, multiple, process_index))
    return inputs


def with_distinct_frames(batch: Mapping[str, Any], context_delta: int, use_branch: bool, *, ordered: bool,
                         multiple: int = 1) -> dict[str, Any]:
    """``batch`` (a device batch with ``frames [B, H + D, ...]``) plus its ``distinct_inputs``
    (this process's index; ``multiple``: its batch shards). A training batch (``ordered=False``)
    of several processes keeps every frame: its capacity would differ between them."""
    if not ordered and jax.process_count() > 1:
        return dict(batch)
    return {**batch, **distinct_inputs(batch["frames"], context_delta, use_branch, ordered=ordered,
                                       multiple=multiple, process_index=jax.process_index() if ordered else 0)}
