"""Training metrics to ``DIR/metrics.jsonl``, TensorBoard and a tqdm progress bar.

One JSON object per line: ``{"step": 20, "loss": ..., <each loss term>, "grad_norm": ...,
"learning_rate": ..., "examples_per_s": ...}``. On resume the writer first drops lines with
``step`` > the restored step (they were computed after the checkpoint and will be recomputed),
so the file never holds a step twice. TensorBoard events go to ``DIR/tensorboard`` through
``tf.summary.write`` (TensorFlow's core writer; the ``tensorboard`` package is not needed).
Only process 0 writes; on other processes every method is a no-op. The run directory may be a
URI (``gs://bucket/run``): the file goes through ``etils.epath`` (``rmjax.paths``) and
``tf.summary`` gets the URI as it is (TensorFlow's own filesystems).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
import tqdm

from rmjax import paths

METRICS_FILE = "metrics.jsonl"


def read_metrics(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Parses a metrics.jsonl; a torn last line (killed mid-write) is skipped with a warning."""
    records = []
    with paths.as_path(path).open() as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                logging.warning("%s:%d is not valid JSON (torn write?); skipped", path, number)
    return records


def _to_python(value) -> float | int:
    value = np.asarray(value)
    if value.shape != ():
        raise ValueError(f"metrics must be scalars, got shape {value.shape}")
    return value.item()


class MetricsWriter:
    """Writes metrics every call; the caller decides the period (``config.log_every``).

    Args:
      workdir: the run directory.
      total_steps: for the progress bar.
      batch_size: global examples per step (for ``examples_per_s``).
      resume_step: the step the run (re)starts from; lines with a larger step are dropped.
      tensorboard: also write TensorBoard events (imports TensorFlow, ~5 s).
      progress: show a tqdm bar with the loss.
    """

    def __init__(
        self,
        workdir: str | os.PathLike,
        *,
        total_steps: int,
        batch_size: int,
        resume_step: int = 0,
        tensorboard: bool = True,
        progress: bool = True,
    ):
        self.enabled = jax.process_index() == 0
        workdir = paths.as_path(workdir, "workdir")
        self.path = workdir / METRICS_FILE
        self.batch_size = batch_size
        self._last_step = resume_step
        self._last_time = time.perf_counter()
        self._file = None
        self._summary_writer = None
        self._progress = None
        if not self.enabled:
            return
        workdir.mkdir(parents=True, exist_ok=True)
        self._truncate_after(resume_step)
        self._file = self.path.open("a")
        if tensorboard:
            import tensorflow as tf  # lazy: heavy, and only process 0 needs it

            self._tf = tf
            self._summary_writer = tf.summary.create_file_writer(str(workdir / "tensorboard"))
            self._scalar_metadata = _scalar_summary_metadata()
        if progress:
            self._progress = tqdm.tqdm(
                total=total_steps, initial=resume_step, desc="train", dynamic_ncols=True
            )

    def _truncate_after(self, resume_step: int) -> None:
        if not self.path.exists():
            return
        kept = [record for record in read_metrics(self.path) if record.get("step", 0) <= resume_step]
        paths.write_text_atomic(self.path, "".join(json.dumps(record) + "\n" for record in kept))

    def write(self, step: int, metrics: Mapping[str, Any]) -> dict[str, Any]:
        """Logs ``metrics`` (scalars, e.g. the train step's output) at ``step``.

        Adds ``examples_per_s`` over the steps since the previous call. Blocks on the metric
        values (the caller's only device sync). Returns the record written.
        """
        record: dict[str, Any] = {"step": int(step)}
        record.update({name: _to_python(value) for name, value in jax.device_get(dict(metrics)).items()})
        now = time.perf_counter()
        if step > self._last_step:
            elapsed = max(now - self._last_time, 1e-9)
            record["examples_per_s"] = (step - self._last_step) * self.batch_size / elapsed
        self._last_step, self._last_time = step, now
        if not self.enabled:
            return record
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if self._summary_writer is not None:
            with self._summary_writer.as_default():
                for name, value in record.items():
                    if name != "step":
                        self._tf.summary.write(
                            name, float(value), step=int(step), metadata=self._scalar_metadata
                        )
        if self._progress is not None:
            self._progress.update(int(step) - self._progress.n)
            if "loss" in record:
                self._progress.set_postfix(loss=f"{record['loss']:.4g}")
        return record

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._summary_writer is not None:
            self._summary_writer.flush()
            self._summary_writer.close()
        if self._progress is not None:
            self._progress.close()


def _scalar_summary_metadata():
    """TensorBoard's ``scalars`` plugin tag, so tf.summary.write values show as scalars."""
    from tensorflow.core.framework import summary_pb2  # lazy, as tensorflow in MetricsWriter.__init__

    return summary_pb2.SummaryMetadata(
        plugin_data=summary_pb2.SummaryMetadata.PluginData(plugin_name="scalars")
    ).SerializeToString()
