"""Configuration of the input pipelines: which dataset, how its keys map, and how to sample.

``DatasetSpec`` maps an RLDS dataset's flat tfds keys (``steps/observation/image``) onto
rmjax's (cameras, state, action, instruction, labels), Octo's per-dataset configs in one
small dataclass: ``rmjax_spec(cameras)`` is the identity for datasets rmjax wrote, and
``DatasetSpec(image_keys={"front": "steps/observation/image"}, ...)`` adapts an Open
X-Embodiment one. ``DataConfig`` holds the sampling (window H, context interval delta,
tau range), image size, augmentation, batch size, seed, label budget and bad-episode policy.
Both are frozen dataclasses; ``DataConfig.from_dict`` builds one from an ml_collections
``ConfigDict`` (``config.data.to_dict()``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from rmjax.config_dataclass import check_fields
from rmjax.data import schema


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """Where rmjax's fields live in an RLDS dataset (flat tfds keys, ``/``-joined).

    Attributes:
      image_keys: rmjax camera name -> image key, e.g. ``{"front": "steps/observation/image"}``.
      state_key: ``[T, S]`` float key, or None when the dataset has no state (stage 2 only).
      action_key: ``[T, A]`` float key.
      instruction_key: ``[T]`` or scalar string key, or None to use ``instruction``.
      instruction: the instruction of every episode when ``instruction_key`` is None.
      episode_id_key: scalar string key, or None for ``"<split>_<index>"``.
      task_key: scalar string key, or None to use ``instruction`` as the task.
      label_keys: rmjax label name (``phase``/``failure``/``completion``/``label_mask``) ->
        key; empty for an unlabelled dataset.
    """

    image_keys: Mapping[str, str]
    state_key: str | None = f"steps/observation/{schema.STATE_KEY}"
    action_key: str = f"steps/{schema.ACTION_KEY}"
    instruction_key: str | None = f"steps/{schema.INSTRUCTION_KEY}"
    instruction: str | None = None
    episode_id_key: str | None = "episode_metadata/episode_id"
    task_key: str | None = "episode_metadata/task"
    label_keys: Mapping[str, str] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not self.image_keys:
            raise ValueError("DatasetSpec.image_keys is empty: map at least one camera")
        if self.instruction_key is None and not (self.instruction and self.instruction.strip()):
            raise ValueError("DatasetSpec needs an instruction_key or a non-empty fixed instruction")
        unknown = set(self.label_keys) - set(schema.LABEL_KEYS + (schema.LABEL_MASK_KEY,))
        if unknown:
            raise ValueError(f"DatasetSpec.label_keys has unknown labels {sorted(unknown)}")

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.image_keys)

    @property
    def labelled(self) -> bool:
        return bool(self.label_keys)


def rmjax_spec(cameras: Sequence[str], labelled: bool = True) -> DatasetSpec:
    """The spec of a dataset written by ``data_pipelines.rlds_writer`` (the schema's keys)."""
    labels = {key: f"steps/{key}" for key in schema.LABEL_KEYS + (schema.LABEL_MASK_KEY,)} if labelled else {}
    return DatasetSpec(
        image_keys={camera: f"steps/observation/{schema.image_key(camera)}" for camera in cameras},
        label_keys=labels,
    )


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """One input pipeline.

    Attributes:
      dataset_dir: the RLDS directory (``OUT/<name>/<version>``).
      split: tfds split name.
      cameras: cameras to read (rmjax names; all of the spec's by default).
      image_size: output ``int`` or ``(h, w)``; frames are resized to it when they differ.
      window: H, causal frames per Temporal SFT window.
      context_delta: delta, the fixed interval of the context pair ``(t - delta, t)``.
      tau_min, tau_max: range of the pre-training horizon tau (sampled per example).
      batch_size: the global batch size (all hosts together).
      seed: seeds the order, tau, pair offsets and augmentation.
      shuffle: shuffle examples each epoch (evaluation never shuffles).
      pairs: Temporal SFT batches hold pairs of overlapping windows (rows 2k, 2k+1).
      label_budget: a budget name from the manifest (``budgets.BUDGET_MANIFEST``), or None.
      augment: random crop (``crop_scale`` of each side) and brightness (+-``brightness``),
        the same across all frames and cameras of one example (and both rows of a pair).
      normalize: normalise state and action with the dataset statistics.
      skip_bad_episodes: skip (and count in the report) episodes that fail the checks,
        instead of raising.
      verify_episodes: read and check every episode at start-up even when the split has an
        episode index (``rmjax.data.index``; without one the pipelines always do).
      spec: key mapping (None: the rmjax schema keys for ``cameras``).
      num_parallel_reads: examples read at once (I/O: the threads reading their frames'
        bytes; raise it for remote storage).
      num_parallel_calls: examples decoded at once (CPU: image decoding and augmentation);
        -1 (here and in ``num_parallel_reads``) lets tf.data choose.
      prefetch: batches prefetched.
    """

    dataset_dir: str
    split: str = "train"
    cameras: tuple[str, ...] | None = None
    image_size: int | tuple[int, int] = 128
    window: int = 8
    context_delta: int = 4
    tau_min: int = 1
    tau_max: int = 8
    batch_size: int = 8
    seed: int = 0
    shuffle: bool = True
    pairs: bool = True
    label_budget: str | None = None
    augment: bool = False
    crop_scale: float = 0.9
    brightness: float = 0.1
    normalize: bool = True
    skip_bad_episodes: bool = False
    verify_episodes: bool = False
    spec: DatasetSpec | None = None
    num_parallel_reads: int = 4
    num_parallel_calls: int = 2
    prefetch: int = 2

    def __post_init__(self):
        if self.window < 1 or self.context_delta < 1:
            raise ValueError(f"window ({self.window}) and context_delta ({self.context_delta}) must be >= 1")
        if not 1 <= self.tau_min <= self.tau_max:
            raise ValueError(f"need 1 <= tau_min ({self.tau_min}) <= tau_max ({self.tau_max})")
        if self.batch_size < 1:
            raise ValueError(f"batch_size {self.batch_size} < 1")
        for name in ("num_parallel_reads", "num_parallel_calls"):
            if getattr(self, name) < 1 and getattr(self, name) != -1:
                raise ValueError(f"{name} ({getattr(self, name)}) must be >= 1, or -1 for tf.data.AUTOTUNE")
        if not 0.0 < self.crop_scale <= 1.0:
            raise ValueError(f"crop_scale {self.crop_scale} must be in (0, 1]")
        if self.cameras is not None and self.spec is not None:
            missing = set(self.cameras) - set(self.spec.cameras)
            if missing:
                raise ValueError(f"cameras {sorted(missing)} are not in the spec's {self.spec.cameras}")

    @property
    def dataset_spec(self) -> DatasetSpec:
        if self.spec is not None:
            return self.spec
        if self.cameras is None:
            raise ValueError("DataConfig needs `cameras` (or a `spec`)")
        return rmjax_spec(self.cameras)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.cameras) if self.cameras is not None else self.dataset_spec.cameras

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "DataConfig":
        """From a plain dict or a ConfigDict section (``config.data``) using the field names;
        lists become tuples, a ``spec`` mapping a ``DatasetSpec``. An unknown key is a
        ValueError naming the closest fields."""
        values = values.to_dict() if hasattr(values, "to_dict") else dict(values)
        check_fields(cls, values)
        if isinstance(values.get("spec"), Mapping):
            check_fields(DatasetSpec, values["spec"])
            values["spec"] = DatasetSpec(**values["spec"])
        for key in ("cameras", "image_size"):
            if isinstance(values.get(key), list):
                values[key] = tuple(values[key])
        return cls(**values)

    def held_out(self, split: str, **changes) -> "DataConfig":
        """This pipeline on ``split`` for evaluation: same window, delta, cameras and image size;
        one ordered pass, no pairs, no augmentation, no label budget (``changes`` on top)."""
        return dataclasses.replace(self, **{"split": split, "shuffle": False, "pairs": False, "augment": False,
                                            "label_budget": None, **changes})
