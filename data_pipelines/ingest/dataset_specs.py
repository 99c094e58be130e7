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

used as ``DataConfig(dataset_dir, spec="spec.json", ...)`` or from the command line,
``--config.data.spec=spec.json`` (``launch.pretrain``, ``launch.monitor``; ``launch.evaluate``
and ``launch.replay`` take ``--spec``). ``state_key`` may list several keys, concatenated in
that order (e.g. ``["steps/observation/joint_state", "steps/observation/gripper_state"]``).
To start one,

  python -m data_pipelines.ingest.dataset_specs --dataset DIR [--out spec.json]

lists the dataset's keys and writes a suggested spec (image features under ``steps/``, the
float state vectors: state/proprio/joint_pos/robot_state or ``*_state`` keys, sorted,
``steps/action``, an ``*instruction*`` text key, rmjax label keys).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence

import numpy as np
import tensorflow_datasets as tfds
from etils import epath

from rmjax.data import schema
from rmjax.data.config import DatasetSpec, load_dataset_spec  # noqa: F401 - load_dataset_spec: this module's API

# Float observation vectors taken as robot state: these names, or names ending in "_state"
# (Open X-Embodiment's joint_state + gripper_state ...), concatenated in sorted key order
# (reorder them in the spec as the model should see them).
_STATE_NAMES = ("state", "proprio", "joint_pos", "robot_state")


def save_dataset_spec(spec: DatasetSpec, path: str) -> None:
    epath.Path(path).write_text(json.dumps(dataclasses.asdict(spec), indent=1))


def suggest_spec(dataset_dir: str) -> DatasetSpec:
    """A best-guess spec from a dataset's features (check it before use)."""
    features = tfds.builder_from_directory(dataset_dir).info.features
    flat = _flat_features(features)
    images = {key.rsplit("/", 1)[-1].removeprefix("image_") or "image": key for key, feature in flat.items()
              if key.startswith("steps/") and isinstance(feature, tfds.features.Image)}
    if not images:
        raise ValueError(f"{dataset_dir} has no image features under steps/: {sorted(flat)}")
    states = [key for key, feature in flat.items() if key.startswith("steps/observation/")
              and isinstance(feature, tfds.features.Tensor) and np.dtype(feature.np_dtype).kind == "f"
              and len(feature.shape) <= 1 and _is_state_name(key.rsplit("/", 1)[-1])]
    state = states[0] if len(states) == 1 else (states or None)
    texts = [k for k, f in flat.items() if isinstance(f, tfds.features.Text)]
    instruction = next((k for k in texts if "instruction" in k), None)
    episode_id = next((k for k in texts if k.endswith("episode_id")), None)
    task = next((k for k in texts if k.endswith("/task")), None)
    labels = {name: f"steps/{name}" for name in schema.LABEL_KEYS + (schema.LABEL_MASK_KEY,)
              if f"steps/{name}" in flat}
    return DatasetSpec(image_keys=images, state_key=state, action_key="steps/action", instruction_key=instruction,
                       instruction=None if instruction else "do the task", episode_id_key=episode_id, task_key=task,
                       label_keys=labels)


def _is_state_name(name: str) -> bool:
    return name in _STATE_NAMES or name.endswith("_state")


def _flat_features(feature, prefix: str = "") -> dict:
    """``{flat key: feature}`` in sorted key order (a FeaturesDict read back from a dataset
    directory does not keep one order from run to run)."""
    if isinstance(feature, tfds.features.Dataset):
        feature = feature.feature
    if isinstance(feature, tfds.features.FeaturesDict):
        flat = {}
        for name, child in sorted(feature.items()):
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
