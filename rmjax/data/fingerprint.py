"""Content digests of a dataset: whether two builds of a corpus hold the same data, and where not.

Training on these CPUs is exactly repeatable on one machine, but a benchmark built again on
another machine has given another monitor; without a record of the data nobody can say
whether the data or the training moved. The writer (``data_pipelines.rlds_writer``) therefore
stores ``schema.FINGERPRINT_FILE`` beside the data::

  {"version": 1, "cameras": [names, sorted], "labelled": bool,
   "digest": {"trajectories": hex, "frames": hex},              the whole dataset
   "splits": {split: {"digest": {"trajectories": hex, "frames": hex},
                      "episodes": {episode_id: {"trajectories": hex, "frames": hex}}}}}

Per episode two SHA-256 digests over the arrays in a fixed order, each prefixed by its name,
dtype and shape, in little-endian C order:

* ``trajectories``: what the simulator, the scripted expert and the labeller decide: episode
  id, task, instruction, seed, failure type, action repeat, success, state, action, reward and
  (in a labelled dataset) phase, failure, completion and label mask;
* ``frames``: every camera's pixels (uint8 ``[T, H, W, 3]``, cameras in name order; the
  pixels given to the writer, which for a JPEG dataset are not the ones it stores).

A split's digest runs over its episodes' digests in episode-id order (the order the episodes
were written in does not matter), the dataset's over its splits' in name order. Two builds
whose trajectories agree and whose frames do not were rendered differently (another renderer
or CPU), not simulated differently. ``compare`` names the first episode and part that differ.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence

import numpy as np

from rmjax import paths
from rmjax.data import schema

VERSION = 1
PARTS = ("trajectories", "frames")
TEXT_FIELDS = ("episode_id", "task", "instruction", "failure_type")


def _update(digest, name: str, value) -> None:
    """Feeds ``name``, dtype, shape and the little-endian C-order bytes of ``value`` to ``digest``."""
    array = np.asarray(value)
    if array.dtype == bool:
        array = array.astype(np.uint8)
    array = array.astype(array.dtype.newbyteorder("<"), order="C", copy=False)  # 0-d stays 0-d
    digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
    digest.update(array.tobytes())


def episode_digests(episode: schema.Episode, cameras: Sequence[str], labelled: bool) -> dict[str, str]:
    """``{"trajectories": hex, "frames": hex}`` of one episode as a dataset of ``cameras`` stores it
    (``labelled``: its labels count, as the labelled dataset stores them)."""
    trajectories = hashlib.sha256()
    for name in TEXT_FIELDS:
        trajectories.update(f"{name}|{getattr(episode, name)}|".encode())
    _update(trajectories, "seed", np.int64(episode.seed))
    _update(trajectories, "action_repeat", np.int32(episode.action_repeat))
    _update(trajectories, "success", np.bool_(episode.success))
    _update(trajectories, "state", np.asarray(episode.state, np.float32))
    _update(trajectories, "action", np.asarray(episode.action, np.float32))
    _update(trajectories, "reward", np.asarray(episode.reward, np.float32))
    if labelled:
        for name in schema.LABEL_KEYS:
            _update(trajectories, name, np.asarray(getattr(episode, name), np.int32))
        _update(trajectories, schema.LABEL_MASK_KEY, np.asarray(episode.label_mask, bool))
    frames = hashlib.sha256()
    for camera in sorted(cameras):
        _update(frames, schema.image_key(camera), np.asarray(episode.images[camera], np.uint8))
    return {"trajectories": trajectories.hexdigest(), "frames": frames.hexdigest()}


def _chain(named_digests: Mapping[str, Mapping[str, str]]) -> dict[str, str]:
    """One digest per part over ``{name: {part: hex}}`` in name order."""
    chained = {part: hashlib.sha256() for part in PARTS}
    for name in sorted(named_digests):
        for part in PARTS:
            chained[part].update(f"{name}|{named_digests[name][part]}|".encode())
    return {part: digest.hexdigest() for part, digest in chained.items()}


class Fingerprinter:
    """Accumulates the digests of a dataset's episodes as they stream through the writer."""

    def __init__(self, cameras: Sequence[str], labelled: bool):
        self.cameras, self.labelled = tuple(sorted(cameras)), bool(labelled)
        self.episodes: dict[str, dict[str, dict[str, str]]] = {}

    def add(self, split: str, episode: schema.Episode) -> None:
        self.episodes.setdefault(split, {})[episode.episode_id] = episode_digests(
            episode, self.cameras, self.labelled)

    def as_dict(self) -> dict:
        splits = {split: {"digest": _chain(episodes), "episodes": dict(sorted(episodes.items()))}
                  for split, episodes in sorted(self.episodes.items())}
        return {"version": VERSION, "cameras": list(self.cameras), "labelled": self.labelled,
                "digest": _chain({split: entry["digest"] for split, entry in splits.items()}),
                "splits": splits}


def fingerprint_path(dataset_dir: str | os.PathLike):
    """``DATASET/fingerprint.json`` as an ``epath.Path``."""
    return paths.as_path(dataset_dir, "dataset_dir") / schema.FINGERPRINT_FILE


def save_fingerprint(dataset_dir: str | os.PathLike, fingerprint: Mapping) -> str:
    """Writes ``DATASET/fingerprint.json`` (atomically: a cut write leaves no half file); returns its path."""
    return str(paths.write_text_atomic(fingerprint_path(dataset_dir), json.dumps(fingerprint, indent=1)))


def load_fingerprint(dataset_dir_or_file: str | os.PathLike) -> dict:
    """The fingerprint of a dataset directory, or a fingerprint JSON file itself."""
    path = paths.as_path(dataset_dir_or_file, "fingerprint")
    if path.is_dir():
        path = path / schema.FINGERPRINT_FILE
    if not path.exists():
        raise FileNotFoundError(f"fingerprint {path} not found (written by write_rlds_dataset, or "
                                "`python -m data_pipelines.fingerprint DATASET --write` for older datasets)")
    fingerprint = json.loads(path.read_text())
    if fingerprint.get("version") != VERSION:
        raise ValueError(f"{path}: fingerprint version {fingerprint.get('version')!r}, this code reads {VERSION}")
    return fingerprint


def compare(first: Mapping, second: Mapping) -> list[str]:
    """What differs between two fingerprints, in words; [] when they hold the same data.

    Per part, the differing split and its first differing episode (in id order), and the
    episodes only one of them holds."""
    differences = []
    for key in ("cameras", "labelled"):
        if first[key] != second[key]:
            differences.append(f"{key}: {first[key]!r} against {second[key]!r}")
    splits = sorted(set(first["splits"]) | set(second["splits"]))
    for split in splits:
        if split not in first["splits"] or split not in second["splits"]:
            differences.append(f"split {split!r}: only in the {'first' if split in first['splits'] else 'second'}")
            continue
        ours, theirs = first["splits"][split]["episodes"], second["splits"][split]["episodes"]
        for side, only in (("first", sorted(set(ours) - set(theirs))), ("second", sorted(set(theirs) - set(ours)))):
            if only:
                differences.append(f"split {split!r}: {len(only)} episode{'s' * (len(only) > 1)} only in the "
                                   f"{side} (first: {only[0]})")
        shared = sorted(set(ours) & set(theirs))
        for part in PARTS:
            differing = [e for e in shared if ours[e][part] != theirs[e][part]]
            if differing:
                differences.append(f"split {split!r}: {part} differ in {len(differing)} of {len(shared)} "
                                   f"episodes (first: {differing[0]})")
    return differences
