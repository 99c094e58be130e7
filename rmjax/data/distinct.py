"""The distinct frames of a batch of windows, so that each is encoded once.

Consecutive windows of an ordered pass (``pipeline.make_eval_iterator``: the window ending at
t + 1 holds the frames of the one ending at t but its first, plus one) share all but one
frame. A batch of B such windows of F frames each holds at most ``B + F - 1`` distinct frames
however many episodes it spans: a run of k windows of one episode holds at most ``k + F - 1``,
and an episode's first windows only repeat its frame 0 before the episode start. The host
finds them by content (``distinct_frames``); the monitor
(``rmjax.models.monitor.MonitorModel.__call__``) runs its vision towers on those only and
gathers their tokens back, instead of encoding B * F frames::

  frame_source  int32 [U]     flat index ``row * F + position`` of each distinct frame (slots
                              past the distinct ones repeat the first)
  frame_index   int32 [B, F]  the distinct frame at each (row, position): frames[b, f] ==
                              frames.reshape(B * F, ...)[frame_source[frame_index[b, f]]]

Frames are equal when their bytes are (dict keys: a hash, then an exact comparison), so the
result never depends on the pipeline's conventions. Shuffled training batches hold far more
distinct frames than an ordered pass; ``distinct_inputs`` gives ``{}`` for them (the model
then encodes every frame).

With several processes each deduplicates its own rows; ``process_index`` turns the indices
into the global batch's, whose rows of process p are ``p * B .. (p + 1) * B - 1`` (as
``pipeline``'s ``overlap_partner``).
"""

from __future__ import annotations

import numpy as np

DISTINCT_FRAME_KEYS = ("frame_source", "frame_index")


def ordered_pass_capacity(rows: int, frames_per_row: int, multiple: int = 1) -> int:
    """``rows + frames_per_row - 1`` (the most distinct frames of an ordered pass's batch),
    rounded up to a multiple of ``multiple`` (the batch shards of one process)."""
    if rows < 1 or frames_per_row < 1 or multiple < 1:
        raise ValueError(f"ordered_pass_capacity: rows={rows}, frames_per_row={frames_per_row} and "
                         f"multiple={multiple} must be >= 1")
    bound = rows + frames_per_row - 1
    return -(-bound // multiple) * multiple


def distinct_frames(frames: np.ndarray, capacity: int, process_index: int = 0
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """``frames [B, F, ...]`` -> ``(frame_source [capacity], frame_index [B, F])`` int32 (module
    docstring), or None when the batch holds more than ``capacity`` distinct frames."""
    frames = np.asarray(frames)
    if frames.ndim < 3:
        raise ValueError(f"distinct_frames: frames must be [B, F, ...] (one image or camera stack per "
                         f"position), got shape {frames.shape}")
    if capacity < 1:
        raise ValueError(f"distinct_frames: capacity must be >= 1, got {capacity}")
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
    source = np.full(capacity, sources[0], np.int32)
    source[:len(sources)] = sources
    return (source + process_index * rows * per_row).astype(np.int32), \
        (index.reshape(rows, per_row) + process_index * capacity).astype(np.int32)


def distinct_inputs(frames: np.ndarray, multiple: int = 1, process_index: int = 0) -> dict[str, np.ndarray]:
    """``{"frame_source", "frame_index"}`` of ``frames [B, F, ...]`` at the ordered-pass capacity
    (rounded to ``multiple``), or ``{}`` when the batch holds more distinct frames than that."""
    rows, per_row = np.shape(frames)[:2]
    found = distinct_frames(frames, ordered_pass_capacity(rows, per_row, multiple), process_index)
    return {} if found is None else dict(zip(DISTINCT_FRAME_KEYS, found))
