"""Writes rmjax episodes as an RLDS dataset through tensorflow-datasets.

The result is a plain tfds directory (``OUT/<name>/<version>/``) that any tfds user reads with
``tfds.builder_from_directory(path).as_dataset(split=...)``; the layout is the one documented
in ``rmjax/data/schema.py``. Beside it, ``schema.STATISTICS_FILE`` holds the state/action
statistics, accumulated while the episodes stream through (episodes may come from a
generator; nothing but the current episode is held in memory), ``schema.FINGERPRINT_FILE`` the
content digests of every episode (``rmjax.data.fingerprint``), and ``episode_index/`` the
episode index (``rmjax.data.index``: the pipelines start without reading the episodes and read
only the frames an example uses), written by reading the shards back once.

Conventions: ``is_terminal`` is set on the last step of a successful episode (the task ended
in a terminal state); other episodes end by truncation. ``discount`` is 1 everywhere.
Unlabelled datasets (``labelled=False``) store no label keys at all.

Usage::

    path = write_rlds_dataset(out_dir, episodes, name="metaworld_tiny", cameras=("corner",),
                              image_size=128, state_dim=39, action_dim=4, labelled=True)
    path = write_rlds_dataset(out_dir, splits={"train": train_eps, "test": test_eps}, ...)
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import tensorflow_datasets as tfds

from rmjax.data import schema
from rmjax.data.fingerprint import Fingerprinter, save_fingerprint
from rmjax.data.index import write_index
from rmjax.data.statistics import RunningStatistics, save_statistics
from rmjax.data.validation import EpisodeError, image_hw, validate_episode

VERSION = "1.0.0"
IMAGE_ENCODINGS = ("png", "jpeg")


def features_dict(*, cameras: Sequence[str], image_size, state_dim: int, action_dim: int, labelled: bool,
                  image_encoding: str = "png") -> tfds.features.FeaturesDict:
    """The tfds feature spec of an rmjax RLDS dataset (``image_size=None``: any size)."""
    height, width = (None, None) if image_size is None else image_hw(image_size)
    observation = {
        schema.image_key(camera): tfds.features.Image(shape=(height, width, 3), encoding_format=image_encoding)
        for camera in cameras
    }
    observation[schema.STATE_KEY] = tfds.features.Tensor(shape=(state_dim,), dtype=np.float32)
    steps = {
        "observation": observation,
        schema.ACTION_KEY: tfds.features.Tensor(shape=(action_dim,), dtype=np.float32),
        schema.INSTRUCTION_KEY: tfds.features.Text(),
        "is_first": tfds.features.Scalar(dtype=np.bool_),
        "is_last": tfds.features.Scalar(dtype=np.bool_),
        "is_terminal": tfds.features.Scalar(dtype=np.bool_),
        "reward": tfds.features.Scalar(dtype=np.float32),
        "discount": tfds.features.Scalar(dtype=np.float32),
    }
    if labelled:
        for key in schema.LABEL_KEYS:
            steps[key] = tfds.features.Scalar(dtype=np.int32)
        steps[schema.LABEL_MASK_KEY] = tfds.features.Scalar(dtype=np.bool_)
    metadata = {
        "episode_id": tfds.features.Text(),
        "task": tfds.features.Text(),
        "seed": tfds.features.Scalar(dtype=np.int64),
        "failure_type": tfds.features.Text(),
        "action_repeat": tfds.features.Scalar(dtype=np.int32),
        "success": tfds.features.Scalar(dtype=np.bool_),
    }
    return tfds.features.FeaturesDict({"steps": tfds.features.Dataset(steps), "episode_metadata": metadata})


def episode_to_example(episode: schema.Episode, *, cameras: Sequence[str], labelled: bool) -> dict:
    """A validated :class:`schema.Episode` -> the nested dict tfds encodes."""
    num_steps = episode.num_steps
    step_index = np.arange(num_steps)
    is_last = step_index == num_steps - 1
    steps = {
        "observation": {schema.image_key(c): episode.images[c] for c in cameras},
        schema.ACTION_KEY: episode.action,
        schema.INSTRUCTION_KEY: [episode.instruction] * num_steps,
        "is_first": step_index == 0,
        "is_last": is_last,
        "is_terminal": is_last & bool(episode.success),
        "reward": episode.reward,
        "discount": np.ones(num_steps, np.float32),
    }
    steps["observation"][schema.STATE_KEY] = episode.state
    if labelled:
        for key in schema.LABEL_KEYS:
            steps[key] = getattr(episode, key)
        steps[schema.LABEL_MASK_KEY] = episode.label_mask
    metadata = {
        "episode_id": episode.episode_id,
        "task": episode.task,
        "seed": int(episode.seed),
        "failure_type": episode.failure_type,
        "action_repeat": int(episode.action_repeat),
        "success": bool(episode.success),
    }
    return {"steps": steps, "episode_metadata": metadata}


def write_rlds_dataset(
    out_dir: str,
    episodes: Iterable[schema.Episode] | None = None,
    *,
    name: str,
    cameras: Sequence[str],
    image_size: int | Sequence[int],
    state_dim: int,
    action_dim: int,
    labelled: bool,
    split: str = "train",
    splits: Mapping[str, Iterable[schema.Episode]] | None = None,
    image_encoding: str = "png",
    statistics_splits: Sequence[str] | None = None,
    description: str = "",
    overwrite: bool = False,
    num_shards: int | None = None,
) -> str:
    """Validates and writes episodes as RLDS; returns the dataset directory.

    Args:
      out_dir: parent directory; the dataset lands in ``out_dir/<name>/<VERSION>``.
      episodes: episodes of the single split ``split`` (or pass ``splits`` instead).
      name: dataset name (a Python identifier, tfds naming rules).
      cameras: camera names; images are stored as ``steps/observation/image_<camera>``.
      image_size: ``int`` or ``(height, width)`` every image must have.
      state_dim, action_dim: ``S`` and ``A``.
      labelled: store phase/failure/completion/label_mask (every episode must carry them).
      splits: ``{split_name: episodes}`` to write several splits into one dataset.
      image_encoding: ``"png"`` (lossless, default) or ``"jpeg"`` (lossy, ~4x smaller).
      statistics_splits: splits the state/action statistics are computed from (default:
        ``["train"]`` if written, else all splits).
      overwrite: replace an existing dataset at the same path (otherwise it is an error).
      num_shards: TFRecord files per split (default: tfds's choice, 64 MiB - 1 GiB each).

    Returns:
      The directory to pass to ``tfds.builder_from_directory`` and the rmjax pipelines.

    Raises:
      EpisodeError: an episode fails validation (names the episode id and field).
      FileExistsError: the dataset exists and ``overwrite`` is False.
    """
    if (episodes is None) == (splits is None):
        raise ValueError("pass exactly one of `episodes` (with `split`) or `splits`")
    if splits is None:
        splits = {split: episodes}
    if not splits:
        raise ValueError("`splits` is empty")
    if image_encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"image_encoding {image_encoding!r} is not one of {IMAGE_ENCODINGS}")
    if not cameras:
        raise ValueError("`cameras` is empty")
    if statistics_splits is None:
        statistics_splits = ["train"] if "train" in splits else list(splits)
    unknown = set(statistics_splits) - set(splits)
    if unknown:
        raise ValueError(f"statistics_splits {sorted(unknown)} are not among the splits {list(splits)}")

    layout = dict(cameras=tuple(cameras), image_size=image_size, state_dim=state_dim, action_dim=action_dim,
                  labelled=labelled)
    features = features_dict(**layout, image_encoding=image_encoding)
    state_stats, action_stats = RunningStatistics(state_dim), RunningStatistics(action_dim)
    fingerprinter = Fingerprinter(cameras, labelled)
    seen_ids: dict[str, str] = {}
    counts = {split_name: [0, 0] for split_name in splits}  # episodes, steps

    def generate(split_name: str, split_episodes: Iterable[schema.Episode]):
        for episode in split_episodes:
            episode = validate_episode(episode, **layout)
            if episode.episode_id in seen_ids:
                raise EpisodeError(episode.episode_id, "episode_metadata/episode_id",
                                   f"duplicate id (already written in split {seen_ids[episode.episode_id]!r})")
            seen_ids[episode.episode_id] = split_name
            if not labelled and episode.labelled:
                logging.debug("episode %s: labels dropped (unlabelled dataset)", episode.episode_id)
            if split_name in statistics_splits:
                state_stats.update(episode.state)
                action_stats.update(episode.action)
            counts[split_name][0] += 1
            counts[split_name][1] += episode.num_steps
            fingerprinter.add(split_name, episode)
            yield episode.episode_id, episode_to_example(episode, cameras=cameras, labelled=labelled)
        if counts[split_name][0] == 0:
            raise ValueError(f"split {split_name!r} of dataset {name!r} has no episodes")

    dataset_dir = write_tfds(out_dir, name, features, {k: generate(k, v) for k, v in splits.items()},
                             description=description, overwrite=overwrite, num_shards=num_shards)
    statistics = {
        "state": state_stats.as_dict(),
        "action": action_stats.as_dict(),
        "num_episodes": sum(counts[s][0] for s in statistics_splits),
        "num_steps": sum(counts[s][1] for s in statistics_splits),
        "splits": list(statistics_splits),
        "num_episodes_per_split": {s: c[0] for s, c in counts.items()},
        "num_steps_per_split": {s: c[1] for s, c in counts.items()},
    }
    save_statistics(dataset_dir, statistics)
    save_fingerprint(dataset_dir, fingerprinter.as_dict())
    write_index(dataset_dir, validated=True)  # every episode passed validate_episode above
    logging.info("wrote %s: %s", dataset_dir, statistics["num_episodes_per_split"])
    return dataset_dir


def write_tfds(out_dir: str, name: str, features: tfds.features.FeaturesDict,
               examples: Mapping[str, Iterable[tuple[str, dict]]], *, description: str = "",
               overwrite: bool = False, num_shards: int | None = None) -> str:
    """Writes ``{split: iterable of (key, example)}`` with any tfds ``features``; no checks.

    The generic tfds part of ``write_rlds_dataset`` (also used to write foreign-layout
    datasets in tests). Returns ``out_dir/<name>/<VERSION>``.
    """
    dataset_dir = os.path.join(out_dir, name, VERSION)
    if os.path.exists(dataset_dir):
        if not overwrite:
            raise FileExistsError(f"{dataset_dir} exists; pass overwrite=True to replace it")
        shutil.rmtree(dataset_dir)
    builder = _make_builder(name, features, description, examples, out_dir)
    builder.download_and_prepare(
        download_config=tfds.download.DownloadConfig(compute_stats=tfds.download.ComputeStatsMode.SKIP,
                                                     num_shards=num_shards)
    )
    return dataset_dir


def _make_builder(name, features, description, generators, data_dir):
    """A one-off, unregistered ``GeneratorBasedBuilder`` whose splits yield ``generators[split]``."""
    with tfds.core.registered.skip_registration():

        class _RmjaxRlds(tfds.core.GeneratorBasedBuilder):
            VERSION = tfds.core.Version(globals()["VERSION"])

            def _info(self):
                return tfds.core.DatasetInfo(
                    builder=self, description=description or f"rmjax RLDS dataset {name}", features=features,
                    disable_shuffling=True,  # episodes keep the order they were given in
                )

            def _split_generators(self, dl_manager):
                del dl_manager
                return {split_name: self._generate_examples(split_name) for split_name in generators}

            def _generate_examples(self, split_name):
                yield from generators[split_name]

    _RmjaxRlds.name = name
    return _RmjaxRlds(data_dir=data_dir)
