"""Configuration of the input pipelines: which dataset, how its keys map, and how to sample.

``DatasetSpec`` maps an RLDS dataset's flat tfds keys (``steps/observation/image``) onto
rmjax's (cameras, state, action, instruction, labels), Octo's per-dataset configs in one
small dataclass: ``rmjax_spec(cameras)`` is the identity for datasets rmjax wrote, and
``DatasetSpec(image_keys={"front": "steps/observation/image"}, ...)`` adapts an Open
X-Embodiment one (several state keys are concatenated in order). A spec is also a JSON file
(``load_dataset_spec``; ``python -m data_pipelines.ingest.dataset_specs`` suggests one), which
``DataConfig.spec`` may name (``--config.data.spec=SPEC.json``). ``DataConfig`` holds the
sampling (window H, context interval delta, tau range), image size, augmentation, batch size,
seed, label budget and bad-episode policy, and either one dataset (``dataset_dir`` + ``spec``)
or a weighted ``mixture`` of them (``MixtureMember``). All are frozen dataclasses;
``DataConfig.from_dict`` builds one from an ml_collections ``ConfigDict`` (``config.data``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

from rmjax import paths
from rmjax.config_dataclass import check_fields
from rmjax.data import schema


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """Where rmjax's fields live in an RLDS dataset (flat tfds keys, ``/``-joined).

    Attributes:
      image_keys: rmjax camera name -> image key, e.g. ``{"front": "steps/observation/image"}``.
      state_key: ``[T, S]`` float key, or several (``[T, S_i]`` or ``[T]`` each) whose values are
        concatenated in this order into ``[T, sum S_i]``, or None when the dataset has no
        state (stage 2 only).
      action_key: ``[T, A]`` float key.
      instruction_key: ``[T]`` or scalar string key, or None to use ``instruction``.
      instruction: the instruction of every episode when ``instruction_key`` is None.
      episode_id_key: scalar string key, or None for ``"<split>_<index>"``.
      task_key: scalar string key, or None to use ``instruction`` as the task.
      label_keys: rmjax label name (``phase``/``failure``/``completion``/``label_mask``) ->
        key; empty for an unlabelled dataset.
    """

    image_keys: Mapping[str, str]
    state_key: str | tuple[str, ...] | None = f"steps/observation/{schema.STATE_KEY}"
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
        if isinstance(self.state_key, (list, tuple)):
            keys = tuple(self.state_key)
            if not keys or not all(isinstance(key, str) and key for key in keys) or len(set(keys)) < len(keys):
                raise ValueError(f"DatasetSpec.state_key {list(keys)}: expected distinct, non-empty keys")
            object.__setattr__(self, "state_key", keys[0] if len(keys) == 1 else keys)

    @property
    def state_keys(self) -> tuple[str, ...]:
        """The state keys in concatenation order (empty without state)."""
        if self.state_key is None:
            return ()
        return (self.state_key,) if isinstance(self.state_key, str) else tuple(self.state_key)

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


def load_dataset_spec(spec: str | Mapping, where: str = "dataset spec") -> DatasetSpec:
    """A spec from a JSON file's path or a dict (unknown fields are an error naming them and
    the file)."""
    if isinstance(spec, str):
        path = paths.as_path(spec, where)
        if not path.exists():
            raise FileNotFoundError(f"{where}: {spec} does not exist (a DatasetSpec JSON file, e.g. written by "
                                    "python -m data_pipelines.ingest.dataset_specs --dataset DIR --out SPEC.json)")
        try:
            values = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{where}: {spec} is not JSON: {error}") from None
        where = f"{where} {spec}"
    else:
        values = dict(spec)
    if not isinstance(values, Mapping):
        raise ValueError(f"{where}: expected a JSON object of DatasetSpec fields, got {type(values).__name__}")
    known = {field.name for field in dataclasses.fields(DatasetSpec)}
    unknown = set(values) - known
    if unknown:
        raise ValueError(f"{where} has unknown fields {sorted(unknown)}; fields are {sorted(known)}")
    if "image_keys" not in values:
        raise ValueError(f"{where} has no image_keys (camera name -> image key)")
    return DatasetSpec(**values)


def spec_or_none(spec, where: str) -> DatasetSpec | None:
    """``DataConfig.spec`` / ``MixtureMember.spec`` as given: None or "" (the rmjax schema keys),
    a DatasetSpec, a dict of its fields, or the path of its JSON file."""
    if spec is None or isinstance(spec, DatasetSpec):
        return spec
    if isinstance(spec, str) and not spec:
        return None
    return load_dataset_spec(spec, where)


@dataclasses.dataclass(frozen=True)
class MixtureMember:
    """One dataset of ``DataConfig.mixture``: its directory, key mapping (None or "": the rmjax
    schema keys; a DatasetSpec, dict or JSON path), sampling weight (> 0, relative) and label
    budget (a name from its manifest; None: ``DataConfig.label_budget``)."""

    dataset_dir: str
    spec: DatasetSpec | None = None
    weight: float = 1.0
    label_budget: str | None = None

    def __post_init__(self):
        if not self.dataset_dir:
            raise ValueError("DataConfig.mixture: a member has an empty dataset_dir")
        object.__setattr__(self, "spec", spec_or_none(self.spec, f"DataConfig.mixture[{self.dataset_dir}].spec"))
        weight = self.weight
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(weight) or weight <= 0:
            raise ValueError(f"DataConfig.mixture[{self.dataset_dir}].weight={weight!r}: weights must be finite "
                             "numbers > 0 (relative sampling rates)")
        object.__setattr__(self, "weight", float(weight))
        if self.label_budget is not None and not (isinstance(self.label_budget, str) and self.label_budget):
            raise ValueError(f"DataConfig.mixture[{self.dataset_dir}].label_budget={self.label_budget!r}: expected a "
                             "budget name (a non-empty string) or None")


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
      spec: key mapping (None or "": the rmjax schema keys for ``cameras``; a dict of
        DatasetSpec fields or the path of its JSON file become a DatasetSpec).
      mixture: instead of ``dataset_dir`` + ``spec``, several datasets (``MixtureMember``s, or
        dicts ``{dataset_dir, spec, weight}``) sampled with probabilities proportional to their
        weights: each training epoch holds, from every member, its share of the members'
        examples in total (members cycled or cut to it), shuffled together; deterministic and
        resumable like one dataset. Evaluation reads every member's split in order, one after
        the other. All members must give the same cameras, state and action sizes.
      num_parallel_reads: examples read at once (the threads reading their frames' bytes and
        decoding those not in the frame cache; raise it for remote storage).
      num_parallel_calls: examples parsed and resized/augmented at once (CPU); -1 (here and in
        ``num_parallel_reads``) lets tf.data choose.
      prefetch: batches prefetched.
      frame_cache_mb: host memory (MiB, per iterator) keeping decoded frames for the windows
        that show them again (``rmjax.data.frame_cache``; least recently used out first): a
        frame appears in up to window + context_delta windows. 0 decodes every time.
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
    mixture: tuple[MixtureMember, ...] = ()
    num_parallel_reads: int = 4
    num_parallel_calls: int = 2
    prefetch: int = 2
    frame_cache_mb: int = 2048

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
        if self.frame_cache_mb < 0:
            raise ValueError(f"frame_cache_mb ({self.frame_cache_mb}) must be >= 0 (0: no cache)")
        if not 0.0 < self.crop_scale <= 1.0:
            raise ValueError(f"crop_scale {self.crop_scale} must be in (0, 1]")
        object.__setattr__(self, "spec", spec_or_none(self.spec, "DataConfig.spec"))
        members = tuple(member if isinstance(member, MixtureMember) else _member(member, index)
                        for index, member in enumerate(self.mixture or ()))
        object.__setattr__(self, "mixture", members)
        if members and (self.dataset_dir or self.spec is not None):
            raise ValueError("DataConfig: give dataset_dir (+ spec) or a mixture, not both (dataset_dir="
                             f"{self.dataset_dir!r}, mixture of {len(members)})")
        if len({member.dataset_dir for member in members}) < len(members):
            raise ValueError(f"DataConfig.mixture names a dataset twice: {[m.dataset_dir for m in members]}")
        for member in self.members:
            if self.cameras is not None and member.spec is not None:
                missing = set(self.cameras) - set(member.spec.cameras)
                if missing:
                    raise ValueError(f"cameras {sorted(missing)} are not in the spec's {member.spec.cameras} "
                                     f"({member.dataset_dir})")

    @property
    def members(self) -> tuple[MixtureMember, ...]:
        """The datasets read: the mixture's, or the one ``dataset_dir`` (weight 1)."""
        if self.mixture:
            return self.mixture
        return (MixtureMember(self.dataset_dir, self.spec),) if self.dataset_dir else ()

    @property
    def data_name(self) -> str | list[str]:
        """What a provenance records as the data read: ``dataset_dir``, or the mixture's directories."""
        return self.dataset_dir or [member.dataset_dir for member in self.members]

    @property
    def dataset_spec(self) -> DatasetSpec:
        """The spec of the (first) dataset: its own, or the rmjax schema keys of ``cameras``."""
        spec = self.members[0].spec if self.members else self.spec
        if spec is not None:
            return spec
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
        for key in ("cameras", "image_size"):
            if isinstance(values.get(key), list):
                values[key] = tuple(values[key])
        values["mixture"] = tuple(values.get("mixture") or ())
        return cls(**values)

    def held_out(self, split: str, **changes) -> "DataConfig":
        """This pipeline on ``split`` for evaluation: same window, delta, cameras and image size;
        one ordered pass, no pairs, no augmentation, no label budget (``changes`` on top; a
        ``label_budget`` given there keeps the mixture members' own budgets too)."""
        mixture = self.mixture if "label_budget" in changes else tuple(
            dataclasses.replace(member, label_budget=None) for member in self.mixture)
        return dataclasses.replace(self, **{"split": split, "shuffle": False, "pairs": False, "augment": False,
                                            "label_budget": None, "mixture": mixture, **changes})


def _member(values, index: int) -> MixtureMember:
    """A ``MixtureMember`` from a ``{dataset_dir, spec, weight}`` mapping (errors name the entry)."""
    values = values.to_dict() if hasattr(values, "to_dict") else values  # a ConfigDict entry
    if not isinstance(values, Mapping):
        raise ValueError(f"DataConfig.mixture[{index}]: expected a dict {{dataset_dir, spec, weight}}, got {values!r}")
    values = dict(values)
    known = {field.name for field in dataclasses.fields(MixtureMember)}
    if set(values) - known or "dataset_dir" not in values:
        raise ValueError(f"DataConfig.mixture[{index}] has fields {sorted(values)}; expected dataset_dir and "
                         f"optionally spec, weight, label_budget")
    return MixtureMember(**values)
