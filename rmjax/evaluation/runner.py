"""The causal evaluation pass: the monitor's prediction at every timestep of every held-out episode.

The prediction at timestep t is the final readout (window position H-1) of the window that
ends at t, exactly what the deployed monitor returns after seeing frame t (paper "Offline
Evaluation"). ``collect_episodes`` runs a ``predict_fn`` over the batches of
``rmjax.data.pipeline.make_eval_iterator`` (every timestep of every episode, in order, the
last batch padded with ``valid = False`` rows), drops the padding, groups the rows per
episode and checks that every timestep 0..T-1 of an episode arrives exactly once, in order.

``predict_fn(batch) -> {"phase_probs": [B, H, K], "p_fail": [B, H], "p_comp": [B, H]}``
takes the eval batch as it comes from the iterator (NumPy, byte strings included); the
monitor's jitted ``predict(params, batch)`` closed over its params is one.

A failure episode is one with a labelled ``failure = 1`` step; every other episode is
nominal (its alarms count as false alarms), so a "transient" fault the expert recovers from
without a failure label is nominal.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
from tqdm import tqdm

from rmjax import metrics
from rmjax.evaluation import motion

PredictFn = Callable[[dict], Mapping[str, Any]]
PREDICTION_KEYS = ("phase_probs", "p_fail", "p_comp")
STRIP_FRAMES = 8


@dataclasses.dataclass
class EpisodeResult:
    """One evaluated episode.

    Attributes:
      episode_id, instruction: from the dataset.
      predictions: per-timestep truth and predictions (``rmjax.metrics.EpisodePredictions``, with
        the frame change of its input frames at every t: ``rmjax.evaluation.motion``).
      phase_probs: float32 [T, K], the final readout's phase distribution at every t.
      strip: timestep -> uint8 [C, h, w, 3], the frame at t (every camera) for the timesteps of
        ``strip_timesteps(T)``; empty when the episode's length was not known in advance.
    """

    episode_id: str
    instruction: str
    predictions: metrics.EpisodePredictions
    phase_probs: np.ndarray
    strip: dict[int, np.ndarray]

    @property
    def num_steps(self) -> int:
        return int(self.phase_probs.shape[0])


def strip_timesteps(num_steps: int, count: int = STRIP_FRAMES) -> np.ndarray:
    """``count`` timesteps spread evenly over ``[0, num_steps - 1]`` (fewer for short episodes)."""
    return np.unique(np.round(np.linspace(0, num_steps - 1, min(count, num_steps))).astype(np.int64))


def _text(value) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _check_outputs(outputs: Mapping[str, Any], batch_size: int, window: int, batch_index: int) -> dict:
    """The final readout of each output as NumPy, with the shapes checked against the batch."""
    missing = [key for key in PREDICTION_KEYS if key not in outputs]
    if missing:
        raise KeyError(f"predict_fn output of batch {batch_index} lacks {missing}; it has {sorted(outputs)}")
    phase_probs = np.asarray(outputs["phase_probs"], np.float32)
    if phase_probs.ndim != 3 or phase_probs.shape[:2] != (batch_size, window):
        raise ValueError(f"predict_fn output phase_probs of batch {batch_index} has shape {phase_probs.shape}, "
                         f"expected [B={batch_size}, H={window}, K]")
    final = {"phase_probs": phase_probs[:, -1]}
    for key in ("p_fail", "p_comp"):
        value = np.asarray(outputs[key], np.float32)
        if value.shape != (batch_size, window):
            raise ValueError(f"predict_fn output {key} of batch {batch_index} has shape {value.shape}, "
                             f"expected [B={batch_size}, H={window}]")
        final[key] = value[:, -1]
    return final


class _EpisodeAccumulator:
    """The rows of one episode as they stream in; checks they come as t = 0, 1, 2, ..."""

    def __init__(self, episode_id: str, instruction: str, strip_at: np.ndarray | None):
        self.episode_id = episode_id
        self.instruction = instruction
        self.strip_at = set() if strip_at is None else {int(t) for t in strip_at}
        self.columns: dict[str, list] = {name: [] for name in
                                         ("phase_probs", "p_fail", "p_comp", "phase", "failure", "completion",
                                          "label_mask", "frame_change", "arm_command")}
        self.strip: dict[int, np.ndarray] = {}

    def add(self, timestep: int, row: dict, frame: np.ndarray) -> None:
        expected = len(self.columns["p_fail"])
        if timestep != expected:
            raise ValueError(f"episode {self.episode_id!r}: got the window ending at t={timestep} after "
                             f"{expected} timesteps; the eval batches must hold every timestep exactly once, in "
                             "order (use rmjax.data.pipeline.make_eval_iterator)")
        for name, column in self.columns.items():
            column.append(row[name])
        if timestep in self.strip_at:
            self.strip[timestep] = frame

    def finish(self) -> EpisodeResult:
        phase_probs = np.stack(self.columns["phase_probs"])
        labels = {name: np.asarray(self.columns[name]) for name in ("phase", "failure", "completion")}
        label_mask = np.asarray(self.columns["label_mask"], bool)
        predictions = metrics.EpisodePredictions(
            true_phase=labels["phase"].astype(np.int64),
            pred_phase=np.argmax(phase_probs, axis=-1).astype(np.int64),
            p_fail=np.clip(np.asarray(self.columns["p_fail"], np.float64), 0.0, 1.0),
            true_fail=labels["failure"],
            p_comp=np.clip(np.asarray(self.columns["p_comp"], np.float64), 0.0, 1.0),
            true_comp=labels["completion"],
            label_mask=label_mask,
            is_nominal=metrics.failure_onset(labels["failure"], label_mask) is None,
            episode_id=self.episode_id,
            instruction=self.instruction,
            frame_change=np.asarray(self.columns["frame_change"], np.float64),
            arm_command=None if None in self.columns["arm_command"] else np.asarray(self.columns["arm_command"],
                                                                                   np.float64),
        )
        return EpisodeResult(self.episode_id, self.instruction, predictions, phase_probs, self.strip)


def collect_episodes(
    batches: Iterable[dict],
    predict_fn: PredictFn,
    *,
    episode_lengths: Mapping[str, int] | None = None,
    strip_frames: int = STRIP_FRAMES,
    progress: bool = True,
) -> list[EpisodeResult]:
    """Runs ``predict_fn`` over every eval batch; returns the episodes in dataset order.

    Args:
      batches: eval batches (``make_eval_iterator`` layout: ``frames [B, H + D, C, h, w, 3]``,
        ``phase/failure/completion/label_mask/timestep [B, H]``, ``episode_id [B]``,
        ``valid [B]``).
      predict_fn: batch -> ``phase_probs [B, H, K], p_fail [B, H], p_comp [B, H]``.
      episode_lengths: episode id -> T. With it, the frames at ``strip_timesteps(T,
        strip_frames)`` are kept for the timeline plots and every episode is checked to be
        complete; without it no frames are kept.
      progress: show a tqdm bar over windows.

    Raises:
      ValueError / KeyError: a batch or a prediction with a missing key or a wrong shape, an
        episode whose timesteps are out of order, repeated, interleaved with another
        episode's, or incomplete.
    """
    finished: dict[str, EpisodeResult] = {}
    current: _EpisodeAccumulator | None = None
    num_windows = 0
    total = None if episode_lengths is None else int(sum(episode_lengths.values()))
    bar = tqdm(total=total, desc="evaluating", unit="window", disable=not progress)
    for batch_index, batch in enumerate(batches):
        missing = [key for key in ("frames", "timestep", "episode_id", "valid", "phase", "failure", "completion",
                                   "label_mask") if key not in batch]
        if missing:
            raise KeyError(f"eval batch {batch_index} lacks {missing}; it has {sorted(batch)}")
        batch_size, window = np.shape(batch["timestep"])
        final = _check_outputs(predict_fn(batch), batch_size, window, batch_index)
        valid = np.asarray(batch["valid"], bool)
        for row_index in np.nonzero(valid)[0]:
            episode_id = _text(batch["episode_id"][row_index])
            if current is None or current.episode_id != episode_id:
                if current is not None:
                    finished[current.episode_id] = current.finish()
                if episode_id in finished:
                    raise ValueError(f"episode {episode_id!r} appears again in batch {batch_index} after other "
                                     "episodes; eval batches must group each episode's timesteps together")
                length = None if episode_lengths is None else episode_lengths.get(episode_id)
                if episode_lengths is not None and length is None:
                    raise KeyError(f"episode {episode_id!r} of batch {batch_index} is not in episode_lengths")
                instruction = _text(batch["instruction"][row_index]) if "instruction" in batch else ""
                current = _EpisodeAccumulator(episode_id, instruction,
                                              None if length is None else strip_timesteps(length, strip_frames))
            row = {key: value[row_index] for key, value in final.items()}
            row.update({key: np.asarray(batch[key])[row_index, -1]
                        for key in ("phase", "failure", "completion", "label_mask")})
            timestep = int(np.asarray(batch["timestep"])[row_index, -1])
            frames = np.asarray(batch["frames"][row_index])                 # [H + D, C, h, w, 3], t last
            row["frame_change"] = motion.frame_change(frames[-2] if timestep else None, frames[-1])
            row["arm_command"] = float(batch["arm_command"][row_index, -1]) if "arm_command" in batch else None
            current.add(timestep, row, frames[-1])
            num_windows += 1
        bar.update(int(valid.sum()))
    bar.close()
    if current is not None:
        finished[current.episode_id] = current.finish()
    if not finished:
        raise ValueError("collect_episodes: the eval batches held no valid window")
    if episode_lengths is not None:
        wrong = {episode_id: (finished[episode_id].num_steps if episode_id in finished else 0, length)
                 for episode_id, length in episode_lengths.items()
                 if episode_id not in finished or finished[episode_id].num_steps != length}
        if wrong:
            raise ValueError("episodes evaluated incompletely, id: (timesteps seen, T): "
                             f"{dict(list(wrong.items())[:5])}")
    logging.info("evaluated %d episodes, %d windows", len(finished), num_windows)
    return list(finished.values())

