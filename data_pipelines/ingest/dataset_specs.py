"""Dataset specs: reading an existing RLDS dataset (Open X-Embodiment, ...) with rmjax's keys.

No conversion is needed: a ``rmjax.data.config.DatasetSpec`` tells the pipelines where the
cameras, state, action and instruction live, and the pipelines resize frames and compute
statistics themselves when the dataset ships none. A spec is a JSON file, e.g. for a dataset
with one camera and no episode ids::

  {"image_keys": {"front": "steps/observation/image"},
   "state_key": "steps/observation/proprio",
   "action_key": "steps/action",
   "instruction_key": "steps/observation/natural_language_instruction",
   "episode_id_key": null, "task_key": null}

used as ``DataConfig(dataset_dir, spec=load_dataset_spec("spec.json"), ...)``. To start one,

  python -m data_pipelines.ingest.dataset_specs --dataset DIR [--out spec.json]

lists the dataset's keys and writes a suggested spec (image features under ``steps/``, a
state/proprio key, ``steps/action``, an ``*instruction*`` text key, rmjax label keys).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Mapping, Sequence

import tensorflow_datasets as tfds

from rmjax.data import schema
from rmjax.data.config import DatasetSpec

_STATE_NAMES = ("state", "proprio", "joint_pos", "robot_state")


def load_dataset_spec(spec: str | Mapping) -> DatasetSpec:
    """A spec from a JSON path or a dict (unknown fields are an error naming them)."""
    if isinstance(spec, str):
        with open(spec) as f:
            spec = json.load(f)
    known = {field.name for field in dataclasses.fields(DatasetSpec)}
    unknown = set(spec) - known
    if unknown:
        raise ValueError(f"dataset spec has unknown fields {sorted(unknown)}; fields are {sorted(known)}")
    return DatasetSpec(**spec)


def save_dataset_spec(spec: DatasetSpec, path: str) -> None:
    with open(path, "w") as f:
        json.dump(dataclasses.asdict(spec), f, indent=1)


def suggest_spec(dataset_dir: str) -> DatasetSpec:
    """A best-guess spec from a dataset's features (check it before use)."""
    features = tfds.builder_from_directory(dataset_dir).info.features
    flat = _flat_features(features)
    images = {key.rsplit("/", 1)[-1].removeprefix("image_") or "image": key for key, feature in flat.items()
              if key.startswith("steps/") and isinstance(feature, tfds.features.Image)}
    if not images:
        raise ValueError(f"{dataset_dir} has no image features under steps/: {sorted(flat)}")
    state = next((k for k in flat if k.startswith("steps/observation/") and k.rsplit("/", 1)[-1] in _STATE_NAMES), None)
    texts = [k for k, f in flat.items() if isinstance(f, tfds.features.Text)]
    instruction = next((k for k in texts if "instruction" in k), None)
    episode_id = next((k for k in texts if k.endswith("episode_id")), None)
    task = next((k for k in texts if k.endswith("/task")), None)
    labels = {name: f"steps/{name}" for name in schema.LABEL_KEYS + (schema.LABEL_MASK_KEY,)
              if f"steps/{name}" in flat}
    return DatasetSpec(image_keys=images, state_key=state, action_key="steps/action", instruction_key=instruction,
                       instruction=None if instruction else "do the task", episode_id_key=episode_id, task_key=task,
                       label_keys=labels)


def _flat_features(feature, prefix: str = "") -> dict:
    if isinstance(feature, tfds.features.Dataset):
        feature = feature.feature
    if isinstance(feature, tfds.features.FeaturesDict):
        flat = {}
        for name, child in feature.items():
            flat.update(_flat_features(child, f"{prefix}{name}/"))
        return flat
    return {prefix.rstrip("/"): feature}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True, help="tfds dataset directory")
    parser.add_argument("--out", default=None, help="write the suggested spec here (JSON)")
    args = parser.parse_args(argv)
    for key, feature in sorted(_flat_features(tfds.builder_from_directory(args.dataset).info.features).items()):
        print(f"{key}: {type(feature).__name__} {getattr(feature, 'shape', '')}")
    spec = suggest_spec(args.dataset)
    print(json.dumps(dataclasses.asdict(spec), indent=1))
    if args.out:
        save_dataset_spec(spec, args.out)


if __name__ == "__main__":
    main()
