"""Dataset statistics of state and action: accumulated once while writing, stored as JSON.

The file (``schema.STATISTICS_FILE`` beside the RLDS data) holds::

  {"state":  {"mean": [S], "std": [S], "min": [S], "max": [S]},
   "action": {"mean": [A], "std": [A], "min": [A], "max": [A]},
   "num_episodes": int, "num_steps": int, "splits": [names the statistics come from],
   "num_episodes_per_split": {split: int}, "num_steps_per_split": {split: int}}

The pipelines normalise with ``(x - mean) / max(std, eps)`` using :func:`normalize`.
"""

from __future__ import annotations

import json
import os

import numpy as np

from rmjax import paths
from rmjax.data import schema

STD_EPS = 1e-6


class RunningStatistics:
    """Exact mean/std/min/max over rows ``[N, D]`` fed in chunks (float64 sums)."""

    def __init__(self, dim: int):
        self.count = 0
        self.total = np.zeros(dim, np.float64)
        self.total_sq = np.zeros(dim, np.float64)
        self.minimum = np.full(dim, np.inf)
        self.maximum = np.full(dim, -np.inf)

    def update(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, np.float64)
        self.count += rows.shape[0]
        self.total += rows.sum(0)
        self.total_sq += (rows * rows).sum(0)
        self.minimum = np.minimum(self.minimum, rows.min(0))
        self.maximum = np.maximum(self.maximum, rows.max(0))

    def as_dict(self) -> dict[str, list[float]]:
        if self.count == 0:
            raise ValueError("no rows were accumulated; statistics are undefined")
        mean = self.total / self.count
        var = np.maximum(self.total_sq / self.count - mean * mean, 0.0)
        return {"mean": mean.tolist(), "std": np.sqrt(var).tolist(),
                "min": self.minimum.tolist(), "max": self.maximum.tolist()}


def statistics_path(dataset_dir: str | os.PathLike):
    """``DATASET/dataset_statistics.json`` as an ``epath.Path`` (``rmjax.paths``: a ``gs://`` dataset too)."""
    return paths.as_path(dataset_dir, "dataset_dir") / schema.STATISTICS_FILE


def save_statistics(dataset_dir: str | os.PathLike, statistics: dict) -> str:
    path = statistics_path(dataset_dir)
    path.write_text(json.dumps(statistics, indent=1))
    return str(path)


def load_statistics(dataset_dir: str | os.PathLike) -> dict:
    """Reads the statistics JSON beside an RLDS dataset (``FileNotFoundError`` names the path)."""
    path = statistics_path(dataset_dir)
    if not path.exists():
        raise FileNotFoundError(f"dataset statistics {path} not found (written by write_rlds_dataset)")
    return json.loads(path.read_text())


def normalize(values: np.ndarray, stats: dict) -> np.ndarray:
    """``(values - mean) / max(std, STD_EPS)`` along the last axis; ``stats`` is one entry."""
    mean = np.asarray(stats["mean"], np.float32)
    std = np.maximum(np.asarray(stats["std"], np.float32), STD_EPS)
    return (values - mean) / std

