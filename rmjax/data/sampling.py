"""Example plans: which (episode, timestep, ...) every row of every batch holds, in pure NumPy.

A plan is computed from the episode lengths and the seed alone, before any record is read.
That gives the pipelines their guarantees: the order is deterministic for a seed, a run
resumed at batch ``k`` starts at row ``k * batch_size`` of the same stream (nothing earlier
is read or decoded), and every host takes a disjoint slice of each global batch (host ``p``
of ``P`` holds rows ``[p * B / P, (p + 1) * B / P)``), so the global batch does not depend on
the number of hosts.

Rows are int64 vectors; the columns of each kind are named in ``*_COLUMNS``. Training
streams are infinite: epoch ``e`` is a fresh permutation drawn from ``(seed, e)``, and epochs
are concatenated (a batch may straddle two epochs).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import numpy as np

# episode: index into the EpisodeTable; end: last timestep of the window; partner_end: end of
# the paired window (-1 without pairs); role: 0 = window a, 1 = window b of a pair; aug_id:
# augmentation seed (shared by the two rows of a pair); valid: 0 for padding rows.
SFT_COLUMNS = ("episode", "end", "partner_end", "role", "aug_id", "valid")
# time: t (the present); tau: horizon of this example.
PRETRAIN_COLUMNS = ("episode", "time", "tau", "aug_id", "valid")

_SFT_STREAM, _PRETRAIN_STREAM, _MIXTURE_STREAM = 1, 2, 3


def sft_epoch(num_steps: np.ndarray, *, window: int, seed: int, epoch: int, shuffle: bool, pairs: bool) -> np.ndarray:
    """One epoch of Temporal SFT rows ``int64 [N, len(SFT_COLUMNS)]``.

    Without pairs: one window per timestep of every episode (windows at the episode start
    are padded). With pairs: for every window a ending at ``t_a <= T - 2``, a window b
    ending ``s`` steps later, ``s ~ U{1, ..., min(H - 1, T - 1 - t_a)}``; the two rows are
    adjacent (a at an even row, b right after), and pairs are shuffled as units.
    """
    rng = np.random.default_rng([seed, _SFT_STREAM, epoch])
    episodes = np.repeat(np.arange(len(num_steps)), num_steps)
    ends = np.concatenate([np.arange(n) for n in num_steps])
    if not pairs:
        order = rng.permutation(len(ends)) if shuffle else np.arange(len(ends))
        aug_id = epoch * len(ends) + np.arange(len(ends))
        return np.stack([episodes[order], ends[order], np.full_like(ends, -1), np.zeros_like(ends), aug_id,
                         np.ones_like(ends)], axis=1)
    if window < 2:
        raise ValueError(f"overlapping window pairs need window >= 2, got {window}")
    room = num_steps[episodes] - 1 - ends  # steps after t_a
    keep = room >= 1
    episodes, ends, room = episodes[keep], ends[keep], room[keep]
    shift = rng.integers(1, np.minimum(window - 1, room) + 1)
    order = rng.permutation(len(ends)) if shuffle else np.arange(len(ends))
    episodes, ends, shift = episodes[order], ends[order], shift[order]
    pair_ids = epoch * len(ends) + np.arange(len(ends))
    ones = np.ones_like(ends)
    row_a = np.stack([episodes, ends, ends + shift, 0 * ones, pair_ids, ones], axis=1)
    row_b = np.stack([episodes, ends + shift, ends, ones, pair_ids, ones], axis=1)
    return np.stack([row_a, row_b], axis=1).reshape(-1, len(SFT_COLUMNS))


def eval_rows(num_steps: np.ndarray) -> np.ndarray:
    """Every timestep of every episode in order: SFT rows without pairs, ``int64 [sum T, 6]``."""
    return sft_epoch(num_steps, window=1, seed=0, epoch=0, shuffle=False, pairs=False)


def pretrain_epoch(num_steps: np.ndarray, *, delta: int, tau_min: int, tau_max: int, seed: int, epoch: int,
                   shuffle: bool) -> np.ndarray:
    """One epoch of pre-training rows ``int64 [N, len(PRETRAIN_COLUMNS)]``.

    One example per present t with ``t - delta >= 0`` and ``t + tau_min <= T - 1``, with
    ``tau ~ U{tau_min, ..., min(tau_max, T - 1 - t)}`` (so t + tau is inside the episode).
    """
    rng = np.random.default_rng([seed, _PRETRAIN_STREAM, epoch])
    first, last = delta, num_steps - 1 - tau_min  # inclusive range of t per episode
    counts = np.maximum(last - first + 1, 0)
    episodes = np.repeat(np.arange(len(num_steps)), counts)
    times = np.concatenate([np.arange(first, first + c) for c in counts]) if len(counts) else np.zeros(0, np.int64)
    tau = rng.integers(tau_min, np.minimum(tau_max, num_steps[episodes] - 1 - times) + 1)
    order = rng.permutation(len(times)) if shuffle else np.arange(len(times))
    aug_id = epoch * len(times) + np.arange(len(times))
    return np.stack([episodes[order], times[order], tau[order], aug_id, np.ones_like(times)], axis=1)


def mixture_counts(sizes: Sequence[int], weights: Sequence[float]) -> np.ndarray:
    """Units per mixture epoch of each member: ``sum(sizes)`` split in proportion to ``weights``
    (largest remainder, ties to the earlier member; at least 1 each). int64 ``[M]``."""
    weights = np.asarray(weights, np.float64)
    if len(weights) != len(sizes) or not len(sizes) or not np.all(np.isfinite(weights)) or np.any(weights <= 0):
        raise ValueError(f"mixture weights {weights.tolist()} for {len(sizes)} members: need one finite weight > 0 each")
    total = int(np.sum(sizes))
    share = total * weights / weights.sum()
    counts = np.floor(share).astype(np.int64)
    remainder = np.argsort(-(share - counts), kind="stable")[: total - int(counts.sum())]
    counts[remainder] += 1
    return np.maximum(counts, 1)


class MixturePlan:
    """Weighted epochs over several members' row streams (``DataConfig.mixture``).

    Mixture epoch ``e`` holds ``counts[i]`` units (``unit`` adjacent rows: 2 for window pairs)
    of member i (``mixture_counts``: the members' units in total, split by weight), taken in
    order from member i's own epochs ``e * R_i, ..., e * R_i + R_i - 1`` (``R_i`` = enough of
    them for ``counts[i]``; an over-weighted member repeats, an under-weighted one is cut), its
    episode column shifted by ``offsets[i]`` and its ``aug_column`` made unique
    (``aug_id * M + i``). The units are then shuffled together (``(seed, e)``), or without
    ``shuffle`` interleaved evenly (member i's k-th unit at ``(k + 0.5) / counts[i]``). Each
    epoch is a pure function of ``e``, so resuming is exact.

    Args:
      member_epochs: ``epoch -> rows [N_i, K]`` per member (every epoch the same N_i).
      weights: relative sampling weights (> 0).
      offsets: each member's first episode in the combined table.
    """

    def __init__(self, member_epochs: Sequence[Callable[[int], np.ndarray]], weights: Sequence[float],
                 offsets: Sequence[int], *, seed: int, shuffle: bool, aug_column: int, unit: int = 1):
        self.member_epochs = list(member_epochs)
        self.offsets = [int(offset) for offset in offsets]
        self.seed, self.shuffle, self.aug_column, self.unit = seed, shuffle, aug_column, unit
        sizes = [len(fn(0)) // unit for fn in self.member_epochs]
        if min(sizes) == 0:
            raise ValueError(f"a mixture member has no example (units per epoch: {sizes})")
        self.counts = mixture_counts(sizes, weights)
        self.repeats = [-(-int(count) // size) for count, size in zip(self.counts, sizes)]

    def epoch(self, epoch: int) -> np.ndarray:
        """Rows ``int64 [sum(counts) * unit, K]`` of mixture epoch ``epoch``."""
        num_members = len(self.member_epochs)
        units, keys = [], []
        for index, (fn, count, repeats) in enumerate(zip(self.member_epochs, self.counts, self.repeats)):
            rows = np.concatenate([fn(epoch * repeats + part) for part in range(repeats)])[: count * self.unit].copy()
            rows[:, 0] += self.offsets[index]  # column 0 is the episode in every plan
            rows[:, self.aug_column] = rows[:, self.aug_column] * num_members + index
            units.append(rows.reshape(int(count), self.unit, rows.shape[1]))
            keys.append((np.arange(count) + 0.5) / count)
        units = np.concatenate(units)
        if self.shuffle:
            order = np.random.default_rng([self.seed, _MIXTURE_STREAM, epoch]).permutation(len(units))
        else:
            order = np.argsort(np.concatenate(keys), kind="stable")
        return units[order].reshape(-1, units.shape[2])


class ExamplePlan:
    """The row stream of one pipeline, sliced per host.

    Args:
      epoch_fn: ``epoch -> rows [N, K]`` (every epoch the same N).
      batch_size: global batch size B; must be divisible by ``process_count``.
      repeat: infinite (training) or one epoch padded to whole batches with ``valid = 0`` rows
        (evaluation).
      pair_rows: rows come in adjacent pairs that must not be split across hosts.
    """

    def __init__(self, epoch_fn: Callable[[int], np.ndarray], *, batch_size: int, process_index: int,
                 process_count: int, repeat: bool, pair_rows: bool = False):
        if batch_size % process_count:
            raise ValueError(f"global batch size {batch_size} is not divisible by {process_count} processes")
        self.local_batch_size = batch_size // process_count
        if pair_rows and self.local_batch_size % 2:
            raise ValueError(f"window pairs need an even per-host batch size, got {self.local_batch_size}")
        self.epoch_fn = epoch_fn
        self.batch_size = batch_size
        self.process_index = process_index
        self.repeat = repeat
        first = epoch_fn(0)
        if len(first) == 0:
            raise ValueError("the plan is empty: no episode is long enough for one example")
        self.epoch_length = len(first)
        self._cache = {0: first}

    @property
    def num_batches(self) -> int | None:
        """Batches in one pass (evaluation), or None for an infinite stream."""
        return None if self.repeat else -(-self.epoch_length // self.batch_size)

    def _epoch(self, epoch: int) -> np.ndarray:
        if epoch not in self._cache:
            self._cache = {epoch: self.epoch_fn(epoch)}  # keep one epoch in memory
        return self._cache[epoch]

    def host_rows(self, start_batch: int = 0) -> Iterator[np.ndarray]:
        """This host's rows from global batch ``start_batch`` on (nothing before is computed)."""
        local = self.local_batch_size
        batch = start_batch
        while self.num_batches is None or batch < self.num_batches:
            start = batch * self.batch_size + self.process_index * local
            for row_index in range(start, start + local):
                epoch, offset = divmod(row_index, self.epoch_length)
                if not self.repeat and epoch > 0:  # evaluation padding: a copy of row 0, invalid
                    row = self._epoch(0)[0].copy()
                    row[-1] = 0
                    yield row
                else:
                    yield self._epoch(epoch)[offset]
            batch += 1
