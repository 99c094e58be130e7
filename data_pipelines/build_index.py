"""Builds the episode index (``rmjax.data.index``) of an existing RLDS dataset, once.

Datasets written by ``data_pipelines.rlds_writer`` have one already. For any other tfds RLDS
directory (Open X-Embodiment, a dataset written before the index existed) this reads every
record once (checking its CRC) and writes ``DIR/episode_index/<split>.{json,layout}``; after
that, every pipeline starts without reading the episodes. The dataset's files are not changed.

  python -m data_pipelines.build_index --dataset DIR [--splits train,test]
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence

from rmjax.data.index import write_index


def main(argv: Sequence[str] | None = None) -> list[str]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True, help="tfds dataset directory (OUT/<name>/<version>)")
    parser.add_argument("--splits", default="", help="comma-separated splits (default: all)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    paths = write_index(args.dataset, [s for s in args.splits.split(",") if s] or None)
    for path in paths:
        print(path)
    return paths


if __name__ == "__main__":
    main()
