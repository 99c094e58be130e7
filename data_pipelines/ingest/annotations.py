"""Monitoring annotations as time intervals (JSON) -> per-step labels of the rmjax schema.

Format (times in seconds from the episode start, on the clock of ``trajectory.npz``'s
``timestamps``)::

  {
    "phases":   [{"start": 0.0, "end": 1.2, "label": "reach"},
                 {"start": 1.2, "end": 2.5, "label": "pick"}, ...],
    "failures": [{"start": 3.4}],            # failed from 3.4 s on ("end": s if recovered)
    "completion": 5.6                        # completed from 5.6 s on; null or absent = never
  }

A step at time ``t`` has the phase whose interval holds it (``start <= t < end``; the last
interval also holds ``t == end``; edges have a 1 us tolerance), failure 1 inside any failure interval, and completion 1
once ``t >= completion``. Phase labels are names from ``schema.PHASES``; ``phases`` must not
be empty. Steps no phase interval covers are unlabelled (``label_mask`` False, for all three
labels). Phase intervals may not overlap.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np

from rmjax.data import schema
from rmjax.data.validation import EpisodeError

ANNOTATION_KEYS = ("phases", "failures", "completion")
TIME_TOLERANCE = 1e-6  # seconds: absorbs float rounding of clock offsets at interval edges


def load_annotations(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def _interval(episode_id, field, item, *, need_end: bool) -> tuple[float, float]:
    if not isinstance(item, Mapping) or "start" not in item:
        raise EpisodeError(episode_id, field, f"must be an object with 'start'{' and end' if need_end else ''}, "
                           f"got {item!r}")
    start = float(item["start"])
    end = item.get("end")
    if end is None:
        if need_end:
            raise EpisodeError(episode_id, field, "has no 'end'")
        end = np.inf
    end = float(end)
    if not np.isfinite(start) or not end >= start:
        raise EpisodeError(episode_id, field, f"interval [{start}, {end}] is not a valid time range")
    return start, end


def labels_from_annotations(annotations: Mapping, timestamps: np.ndarray, episode_id: str) -> dict[str, np.ndarray]:
    """Per-step ``phase/failure/completion int32 [T]`` and ``label_mask bool [T]``.

    ``timestamps``: float ``[T]`` seconds from the episode start.

    Raises:
      EpisodeError: naming the episode and the annotation (``annotations.phases[2].label``).
    """
    unknown = set(annotations) - set(ANNOTATION_KEYS)
    if unknown:
        raise EpisodeError(episode_id, "annotations", f"unknown keys {sorted(unknown)}; expected {ANNOTATION_KEYS}")
    num_steps = len(timestamps)
    phase = np.zeros(num_steps, np.int32)
    covered = np.zeros(num_steps, bool)
    intervals = []
    for index, item in enumerate(annotations.get("phases", [])):
        field = f"annotations.phases[{index}]"
        start, end = _interval(episode_id, field, item, need_end=True)
        label = item.get("label")
        if label not in schema.PHASE_TO_INDEX:
            raise EpisodeError(episode_id, f"{field}.label", f"{label!r} is not a phase of {schema.PHASES}")
        intervals.append((start, end, schema.PHASE_TO_INDEX[label], field))
    if not intervals:
        raise EpisodeError(episode_id, "annotations.phases", "is empty (the phases define the labelled steps)")
    intervals.sort()
    for (_, end_a, _, field_a), (start_b, _, _, field_b) in zip(intervals, intervals[1:]):
        if start_b < end_a:
            raise EpisodeError(episode_id, field_b, f"overlaps {field_a}")
    for position, (start, end, label, _) in enumerate(intervals):
        last = position == len(intervals) - 1
        inside = (timestamps >= start - TIME_TOLERANCE) & (
            (timestamps < end - TIME_TOLERANCE) | (last & (timestamps <= end + TIME_TOLERANCE)))
        phase[inside] = label
        covered |= inside
    failure = np.zeros(num_steps, np.int32)
    for index, item in enumerate(annotations.get("failures", [])):
        start, end = _interval(episode_id, f"annotations.failures[{index}]", item, need_end=False)
        failure[(timestamps >= start - TIME_TOLERANCE) & (timestamps < end - TIME_TOLERANCE)] = 1
    completion = np.zeros(num_steps, np.int32)
    if annotations.get("completion") is not None:
        completion_time = float(annotations["completion"])
        if not np.isfinite(completion_time):
            raise EpisodeError(episode_id, "annotations.completion", f"{completion_time} is not a time")
        completion[timestamps >= completion_time - TIME_TOLERANCE] = 1
    return {"phase": phase, "failure": failure, "completion": completion, "label_mask": covered}
