"""RoboMonitor's frozen-branch context, computed once per timestep of a split instead of per window.

The branch (frozen E_theta + C_phi, ``rmjax.models.monitor``) maps the frame pair (j - D, j) of
a timestep to ``H_j [2CN, d]`` and ``z_j [d]``, and nothing else: without augmentation a
timestep's frames are the same in every window that shows it (H windows in an ordered pass,
~4 training windows per timestep in the study's runs), so the train and eval steps recompute
the same numbers again and again. ``build_branch_context`` computes them once per timestep of
one ordered pass over a split (E_theta on each frame once, C_phi on each pair
(max(j - D, 0), j) once) into a host table; ``BranchContextTable.batch_entries`` gathers a
batch's entries from it, which ``MonitorModel.__call__`` reads instead of running the branch::

  branch_context_tokens float32 [B, H, 2CN, d]  H_j at each window position (j = timestep[:, i])
  branch_summary        float32 [B, H, d]       z_j

A padded position (j < 0, frame 0 before the episode start) takes j = 0's entry: its pair is
frame 0 twice, what the window's frames give. An augmented pipeline shows a timestep's frames
differently in each window, so it cannot use a table (``check_usable``).

Memory: (sum of the split's episode lengths) x (2CN + 1) x d float32 on the host, e.g. 5.2 k
timesteps x 65 x 96 x 4 B = 130 MB for the study's training split. Every process builds the
tables of every episode (a training batch may draw any), so this is for data sets that fit
in host memory; larger ones run the branch in the step (``precompute_branch=False``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Iterable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from rmjax.models.monitor import FrozenBranch


# The pass a table is built from needs each timestep's newest frame only: ``DataConfig`` fields
# for its smallest window (frames t - 1 and t), so it decodes and resizes 2 frames a row, not H + D.
TABLE_PASS_WINDOW = {"window": 1, "context_delta": 1}


@dataclasses.dataclass(frozen=True)
class BranchContextTable:
    """H_j, z_j of every timestep of a split's episodes.

    Attributes:
      context_tokens: ``[N, 2CN, d]`` float32, N = the episodes' lengths summed, episode by episode.
      summary: ``[N, d]`` float32.
      spans: ``{episode_id: (first row, length)}``.
      name: what the table covers (errors name it), e.g. ``"split 'train'"``.
    """

    context_tokens: np.ndarray
    summary: np.ndarray
    spans: Mapping[bytes, tuple[int, int]]
    name: str

    def batch_entries(self, batch: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``monitor.BRANCH_CONTEXT_KEYS`` of a host batch (``episode_id [B]`` bytes, ``timestep [B, H]``
        int, ``valid [B]``): ``branch_context_tokens [B, H, 2CN, d]``, ``branch_summary [B, H, d]``.
        Rows with ``valid`` False (an ordered pass's padding) take row 0 of the table."""
        for key in ("episode_id", "timestep", "valid"):
            if key not in batch:
                raise KeyError(f"BranchContextTable ({self.name}): the batch has no {key!r} (a rmjax.data.pipeline "
                               f"window batch has it); has {sorted(batch)}")
        episode_ids, timestep = np.asarray(batch["episode_id"]), np.asarray(batch["timestep"])
        if timestep.ndim != 2 or episode_ids.shape != timestep.shape[:1]:
            raise ValueError(f"BranchContextTable ({self.name}): timestep must be [B, H] and episode_id [B], got "
                             f"{timestep.shape} and {episode_ids.shape}")
        rows = np.zeros(timestep.shape, np.int64)
        for row, (episode_id, valid) in enumerate(zip(episode_ids, np.asarray(batch["valid"]))):
            if not valid:
                continue
            if episode_id not in self.spans:
                raise KeyError(f"BranchContextTable ({self.name}) has no episode {episode_id!r}: the batch reads "
                               "episodes the table was not built from")
            first, length = self.spans[episode_id]
            times = np.maximum(timestep[row], 0)
            if times.max() >= length:
                raise ValueError(f"BranchContextTable ({self.name}): episode {episode_id!r} has {length} steps, the "
                                 f"batch asks for timestep {int(times.max())}")
            rows[row] = first + times
        return {"branch_context_tokens": self.context_tokens[rows], "branch_summary": self.summary[rows]}


def check_usable(augment: bool, where: str) -> None:
    """A table holds one H_j per timestep: an augmented pipeline (``augment``) has another per window."""
    if augment:
        raise ValueError(f"{where}: the frozen branch's context can be precomputed only without augmentation "
                         "(each window sees its own augmented frames); set precompute_branch=False or "
                         "data.augment=False")


def build_branch_context(model, branch_params, batches: Iterable[Mapping[str, np.ndarray]], *, name: str,
                         pair_chunk: int = 64, progress: bool = True) -> BranchContextTable:
    """One ordered pass (``rmjax.data.pipeline.make_eval_iterator`` batches, read once) -> the table.

    Args:
      model: the ``MonitorModel`` (with ``use_branch``); only its frozen branch runs (``FrozenBranch``).
      branch_params: ``{"branch_visual": ..., "context_encoder": ...}`` (``monitor.branch_params`` of an
        export, or ``monitor.frozen_branch_leaves`` of a monitor's params).
      batches: window batches with ``frames [B, H + D, C, h, w, 3]``, ``timestep [B, H]``,
        ``episode_id [B]``, ``valid [B]``; every timestep of each episode in order (an ordered
        pass): the newest frame of each row (frames[:, -1], timestep t) is encoded.
      name: what the table covers, for errors and logs.
      pair_chunk: pairs per C_phi call (one compiled shape; the last chunk is padded).
      progress: a tqdm bar over the batches.
    """
    branch, delta = FrozenBranch.of(model), model.config.context_delta
    started = time.perf_counter()
    encode = jax.jit(lambda params, frames: branch.apply({"params": params}, frames, method="branch_image_tokens"))
    episodes: dict[bytes, list[np.ndarray]] = {}
    for batch in tqdm(batches, desc=f"branch context ({name})", unit="batch", disable=not progress):
        newest = np.asarray(batch["frames"])[:, -1]                              # [B, C, h, w, 3]
        tokens = np.asarray(encode(branch_params, newest))                      # [B, C, N, Do]
        for row in np.flatnonzero(np.asarray(batch["valid"])):
            episode_id, t = batch["episode_id"][row], int(batch["timestep"][row, -1])
            steps = episodes.setdefault(episode_id, [])
            if t != len(steps):
                raise ValueError(f"build_branch_context ({name}): episode {episode_id!r} gave timestep {t} after "
                                 f"{len(steps)} steps; the batches must be an ordered pass (make_eval_iterator)")
            steps.append(tokens[row])
    if not episodes:
        raise ValueError(f"build_branch_context ({name}): the batches held no valid rows")
    spans, first = {}, 0
    for episode_id, steps in episodes.items():
        spans[episode_id] = (first, len(steps))
        first += len(steps)
    tokens = np.stack([step for steps in episodes.values() for step in steps])     # [N, C, N, Do]
    starts = np.repeat([span[0] for span in spans.values()], [span[1] for span in spans.values()])
    times = np.arange(len(tokens)) - starts
    earlier = starts + np.maximum(times - delta, 0)                                  # row of frame max(j - D, 0)
    context, summary = _pairs(branch, branch_params, tokens, earlier, pair_chunk)
    logging.info("branch context (%s): %d timesteps of %d episodes in %.1f s, %.0f MB", name, len(tokens),
                 len(spans), time.perf_counter() - started, (context.nbytes + summary.nbytes) / 2**20)
    return BranchContextTable(context, summary, spans, name)


def _pairs(branch: FrozenBranch, branch_params, tokens: np.ndarray, earlier: np.ndarray, chunk: int):
    """C_phi on the pairs (tokens[earlier[n]], tokens[n]) for every n, ``chunk`` pairs per call."""
    pair = jax.jit(lambda params, before, now: branch.apply({"params": params}, before, now, method="encode_pair"))
    context, summary = [], []
    for start in range(0, len(tokens), chunk):
        rows = np.arange(start, start + chunk).clip(max=len(tokens) - 1)             # the last chunk padded
        out = pair(branch_params, jnp.asarray(tokens[earlier[rows]]), jnp.asarray(tokens[rows]))
        keep = min(chunk, len(tokens) - start)
        context.append(np.asarray(out["context_tokens"])[:keep])
        summary.append(np.asarray(out["summary"])[:keep])
    return np.concatenate(context), np.concatenate(summary)
