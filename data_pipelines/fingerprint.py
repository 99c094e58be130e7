"""A dataset's content digests (``rmjax.data.fingerprint``): print them, check them, compare builds.

``write_rlds_dataset`` stores ``fingerprint.json`` beside every dataset it writes. This reads it
(or, with ``--verify`` or where there is none, reads every episode of the stored data and
computes it), and with ``--against`` compares it with another build's (a dataset directory or a
fingerprint file, e.g. one committed from another machine): the first differing episode per
split and part (trajectories: simulation or labels; frames: rendering). ``--write`` stores the
computed fingerprint of a dataset written before fingerprints existed. Exits 1 on any difference.

  python -m data_pipelines.fingerprint DATASET [--verify] [--against OTHER] [--write]
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Iterator, Sequence

import tensorflow as tf
import tensorflow_datasets as tfds
import tqdm

from rmjax import paths
from rmjax.data import schema
from rmjax.data.fingerprint import (Fingerprinter, compare, fingerprint_path, load_fingerprint,
                                    save_fingerprint)


def stored_episodes(builder: tfds.core.DatasetBuilder
                    ) -> Iterator[tuple[str, schema.Episode, tuple[str, ...], bool]]:
    """``(split, episode, cameras, labelled)`` for every episode of the dataset ``builder`` reads
    (``tfds.builder_from_directory``), decoded (a step's frames as the dataset stores them)."""
    steps = builder.info.features["steps"]
    cameras = tuple(key[len(schema.IMAGE_KEY_PREFIX):] for key in steps["observation"].keys()
                    if key.startswith(schema.IMAGE_KEY_PREFIX))
    labelled = "phase" in steps.keys()
    for split in sorted(builder.info.splits):
        dataset = builder.as_dataset(split=split, shuffle_files=False).map(
            lambda e: {**e, "steps": e["steps"].batch(1 << 30).get_single_element()})
        for example in tfds.as_numpy(dataset):
            meta, batch = example["episode_metadata"], example["steps"]
            labels = ({key: batch[key] for key in (*schema.LABEL_KEYS, schema.LABEL_MASK_KEY)}
                      if labelled else {})
            yield split, schema.Episode(
                episode_id=meta["episode_id"].decode(), task=meta["task"].decode(),
                instruction=batch[schema.INSTRUCTION_KEY][0].decode(),
                images={c: batch["observation"][schema.image_key(c)] for c in cameras},
                state=batch["observation"][schema.STATE_KEY], action=batch[schema.ACTION_KEY],
                reward=batch["reward"], seed=int(meta["seed"]), failure_type=meta["failure_type"].decode(),
                action_repeat=int(meta["action_repeat"]), success=bool(meta["success"]), **labels), cameras, labelled


def compute_fingerprint(dataset_dir: str) -> dict:
    """The fingerprint of the data as stored under ``dataset_dir`` (reads every episode)."""
    if not (paths.as_path(dataset_dir, "dataset") / "dataset_info.json").exists():
        raise FileNotFoundError(f"{dataset_dir} is not a tfds dataset directory (no dataset_info.json)")
    builder = tfds.builder_from_directory(dataset_dir)
    total = sum(split.num_examples for split in builder.info.splits.values())
    fingerprinter = None
    for split, episode, cameras, labelled in tqdm.tqdm(stored_episodes(builder), total=total,
                                                        desc="fingerprint", unit="ep", dynamic_ncols=True):
        fingerprinter = fingerprinter or Fingerprinter(cameras, labelled)
        fingerprinter.add(split, episode)
    if fingerprinter is None:
        raise ValueError(f"{dataset_dir} holds no episodes")
    return fingerprinter.as_dict()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", help="tfds dataset directory (OUT/<name>/<version>)")
    parser.add_argument("--verify", action="store_true",
                        help="read the stored data and check it against its fingerprint.json")
    parser.add_argument("--against", default="", help="another build: a dataset directory or fingerprint file")
    parser.add_argument("--write", action="store_true",
                        help="store the computed fingerprint (a dataset that has none)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    tf.config.set_visible_devices([], "GPU")

    stored = fingerprint_path(args.dataset)
    had_stored = stored.exists()
    differences = []
    if had_stored and not args.verify:
        fingerprint = load_fingerprint(args.dataset)
    else:
        fingerprint = compute_fingerprint(args.dataset)
        if had_stored:
            differences += [f"stored fingerprint: {d}" for d in compare(load_fingerprint(args.dataset), fingerprint)]
    if args.write:
        print(f"{stored} exists: not written" if had_stored else f"wrote {save_fingerprint(args.dataset, fingerprint)}")
    if args.against:
        differences += [f"against {args.against}: {d}" for d in compare(fingerprint, load_fingerprint(args.against))]
    episodes = sum(len(split["episodes"]) for split in fingerprint["splits"].values())
    print(f"{args.dataset}: {episodes} episodes, trajectories {fingerprint['digest']['trajectories']}, "
          f"frames {fingerprint['digest']['frames']}")
    for difference in differences:
        print(f"DIFFERENT {difference}")
    return 1 if differences else 0


if __name__ == "__main__":
    sys.exit(main())
