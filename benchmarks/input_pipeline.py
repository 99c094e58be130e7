"""Input-pipeline throughput and start-up: windows/s, examples/s per reader count, start-up vs size.

References, measured in the same process:

* throughput: the raw decode rate of plain tfds (``builder.as_dataset`` decoding every frame
  of every episode), in frames/s; each pipeline is reported in examples/s and as decoded
  frames/s relative to it (a ratio near 1: the pipeline costs about what decoding its frames
  costs);
* start-up (building the pre-training iterator and its first batch) on a dataset of N and of
  10 N episodes, with the episode index and without it (the scan), as the ratio 10 N / N
  (1: flat in the number of episodes);
* reuse: CPU per batch of an ordered pass (twice: each validation repeats it) and of training
  pairs (no augmentation, as the CPU variants train), with decoded frames kept
  (``DataConfig.frame_cache_mb``) and the malloc settings of ``import rmjax``
  (``rmjax.host_memory``: a 64 MiB heap top pad, on a CPU host one heap that keeps freed memory),
  as ratios to neither (cache off, glibc's defaults); each of the four in a fresh process,
  its malloc state untouched by the others;
* readers: pre-training examples/s with 1, 2 and 4 readers (``num_parallel_reads`` =
  ``num_parallel_calls``), as ratios to 1 reader, with the index and without (whole-episode
  reads); on a machine with few cores decoding bounds the gain.

  OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python benchmarks/input_pipeline.py \
      [--dataset DIR --cameras a,b,c] [--image-size 128] [--batches 20] [--startup-episodes 20] \
      [--generation-episodes 2] [--reuse-batches 200] [--reuse-rounds 2]

Without ``--dataset`` it writes a synthetic dataset (3 cameras, 128 px, 8 x 60 steps) to a
temporary directory; the start-up datasets are synthetic (1 camera, 64 px, 40 steps). Generation
steps/s comes from ``data_pipelines.metaworld.generate.generate_corpus(write=False)`` on the first
episodes of the tiny preset, when that module imports (0 episodes skips it).
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import os
import shutil
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import tensorflow_datasets as tfds  # noqa: E402

from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset  # noqa: E402
from rmjax import host_memory  # noqa: E402
from rmjax.data.config import DataConfig  # noqa: E402
from rmjax.data.index import INDEX_DIR  # noqa: E402
from rmjax.data.pipeline import make_eval_iterator, make_pretrain_iterator, make_sft_iterator  # noqa: E402


def raw_decode_rate(dataset_dir: str, split: str, max_episodes: int) -> float:
    """Frames/s of plain tfds decoding whole episodes (all cameras)."""
    dataset = tfds.builder_from_directory(dataset_dir).as_dataset(split=split).take(max_episodes)
    start, frames = time.perf_counter(), 0
    for episode in tfds.as_numpy(dataset):
        for step in episode["steps"]:
            frames += sum(1 for key in step["observation"] if key.startswith("image"))
    return frames / (time.perf_counter() - start)


def iterator_rate(make, config: DataConfig, batches: int) -> tuple[float, float]:
    """(examples/s, seconds to build the iterator incl. the scan) after one warm-up batch."""
    start = time.perf_counter()
    iterator = make(config)
    next(iterator)
    build = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(batches):
        next(iterator)
    return batches * config.batch_size / (time.perf_counter() - start), build


def reuse_cpu(config: DataConfig, eval_split: str, batches: int, cache: bool) -> dict[str, float]:
    """CPU ms per batch (all threads) of two ordered passes over ``eval_split`` and of
    ``batches`` training batches; run in a fresh process (``reuse_comparison``)."""
    config = dataclasses.replace(config, frame_cache_mb=config.frame_cache_mb if cache else 0)
    iterators = {"eval": make_eval_iterator(dataclasses.replace(config, split=eval_split, pairs=False,
                                                                augment=False)),
                 "sft": make_sft_iterator(config)}
    cpu = {}
    for name, passes, count in (("eval", 2, iterators["eval"].num_batches), ("sft", 1, batches)):
        for number in range(passes):
            iterators[name].set_state({"batches_consumed": 0})
            start = time.process_time()
            for _ in range(count):
                next(iterators[name])
            cpu[f"{name} pass {number + 1}" if passes > 1 else name] = 1e3 * (time.process_time() - start) / count
    return cpu


def reuse_comparison(config: DataConfig, eval_split: str, batches: int, rounds: int) -> None:
    """The four (frame cache, malloc settings) in turn, ``rounds`` times; each figure the least of its rounds
    (these VMs' speed moves 10-20 % between runs)."""
    spawn = multiprocessing.get_context("spawn")
    settings = ((False, False), (True, False), (False, True), (True, True))
    results = {setting: {} for setting in settings}
    for _ in range(rounds):
        for cache, tuned in settings:
            with host_memory.for_new_processes("auto" if tuned else "glibc"), spawn.Pool(1) as pool:
                cpu = pool.apply(reuse_cpu, (config, eval_split, batches, cache))
            best = results[cache, tuned]
            results[cache, tuned] = {name: min(value, best.get(name, value)) for name, value in cpu.items()}
    reference = results[False, False]
    for (cache, tuned), cpu in results.items():
        label = f"frame cache {'on ' if cache else 'off'}, malloc {'rmjax ' if tuned else 'glibc'}"
        print(f"reuse, {label}: CPU ms/batch (least of {rounds}) " + ", ".join(
            f"{name} {value:.1f} (x{reference[name] / value:.2f})" for name, value in cpu.items()))


def without_index(dataset_dir: str) -> str:
    """A copy of the dataset without its episode index (the pipelines then scan it)."""
    copy = os.path.join(tempfile.mkdtemp(), "no_index")
    shutil.copytree(dataset_dir, copy, ignore=shutil.ignore_patterns(INDEX_DIR))
    return copy


def startup_seconds(config: DataConfig, repeats: int = 2) -> float:
    """Best of ``repeats``: seconds to build the pre-training iterator and get its first batch."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        next(make_pretrain_iterator(config))
        times.append(time.perf_counter() - start)
    return min(times)


def startup_scaling(episodes: int) -> None:
    camera, size = ("front",), 64
    sizes = {}
    for scale in (1, 10):
        data = make_synthetic_episodes(scale * episodes, T=40, cameras=camera, image_size=size, seed=scale)
        indexed = write_synthetic_dataset(tempfile.mkdtemp(), data, cameras=camera, image_size=size, name="startup")
        sizes[scale] = {"index": indexed, "scan": without_index(indexed)}
    for kind in ("index", "scan"):
        seconds = {scale: startup_seconds(DataConfig(paths[kind], cameras=camera, image_size=size, batch_size=8))
                   for scale, paths in sizes.items()}
        print(f"start-up with {'the episode index' if kind == 'index' else 'the scan (no index)'}: "
              f"{seconds[1]:.2f} s at {episodes} episodes, {seconds[10]:.2f} s at {10 * episodes}: "
              f"ratio 10x/1x {seconds[10] / seconds[1]:.2f}")


def reader_scaling(config: DataConfig, batches: int) -> None:
    labels = {"index": "episode index: only the frames read", "scan": "no index: whole episodes read"}
    for kind, dataset_dir in (("index", config.dataset_dir), ("scan", without_index(config.dataset_dir))):
        rates = {}
        for readers in (1, 2, 4):
            reader_config = dataclasses.replace(config, dataset_dir=dataset_dir, num_parallel_reads=readers,
                                                num_parallel_calls=readers)
            rates[readers], _ = iterator_rate(make_pretrain_iterator, reader_config, batches)
        print(f"pretrain examples/s by readers ({labels[kind]}): "
              + ", ".join(f"{r}: {rate:.1f} (x{rate / rates[1]:.2f})" for r, rate in rates.items()))


def generation_rate(episodes: int) -> float | None:
    try:  # optional: Meta-World and MuJoCo come with the [sim] extra
        from data_pipelines.metaworld import generate
    except ImportError as error:
        print(f"generation: skipped ({error})")
        return None
    plans = generate.plan_corpora("tiny")
    corpus = next(iter(plans))
    split = next(iter(plans[corpus]))
    sliced = {corpus: {split: plans[corpus][split][:episodes]}}
    report = generate.generate_corpus(tempfile.mkdtemp(), "tiny", corpora=[corpus], write=False, plans=sliced)
    return float(report["steps_per_second"])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=None)
    parser.add_argument("--cameras", default="")
    parser.add_argument("--split", default="train")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--startup-episodes", type=int, default=20, help="N of the start-up comparison (0: skip)")
    parser.add_argument("--generation-episodes", type=int, default=2)
    parser.add_argument("--eval-split", default=None, help="split of the ordered passes (default: --split)")
    parser.add_argument("--reuse-batches", type=int, default=200, help="training batches of the reuse comparison "
                        "(0: skip it)")
    parser.add_argument("--reuse-rounds", type=int, default=2)
    args = parser.parse_args()

    if args.dataset is None:
        cameras = ("corner", "corner4", "behindGripper")
        episodes = make_synthetic_episodes(8, T=60, cameras=cameras, image_size=args.image_size, seed=0)
        dataset_dir = write_synthetic_dataset(tempfile.mkdtemp(), episodes, cameras=cameras,
                                              image_size=args.image_size, name="benchmark")
    else:
        dataset_dir, cameras = args.dataset, tuple(c for c in args.cameras.split(",") if c)
    config = DataConfig(dataset_dir, split=args.split, cameras=cameras or None, image_size=args.image_size,
                        window=8, context_delta=4, tau_max=8, batch_size=args.batch_size, augment=True)
    num_cameras = len(config.camera_names)

    reference = raw_decode_rate(dataset_dir, args.split, max_episodes=8)
    print(f"reference: plain tfds decode {reference:.0f} frames/s ({num_cameras} cameras, {args.image_size} px)")
    sft, sft_build = iterator_rate(make_sft_iterator, config, args.batches)
    sft_frames = sft * (config.window + config.context_delta) * num_cameras
    print(f"sft windows: {sft:.1f} windows/s (H={config.window}, delta={config.context_delta}, pairs, augment) = "
          f"{sft_frames:.0f} frames/s, ratio to reference {sft_frames / reference:.2f} (build {sft_build:.1f} s)")
    pre, pre_build = iterator_rate(make_pretrain_iterator, config, args.batches)
    pre_frames = pre * 4 * num_cameras
    print(f"pretrain examples: {pre:.1f} examples/s = {pre_frames:.0f} frames/s, ratio to reference "
          f"{pre_frames / reference:.2f} (build {pre_build:.1f} s)")
    no_aug = dataclasses.replace(config, augment=False, pairs=False)
    plain, _ = iterator_rate(make_sft_iterator, no_aug, args.batches)
    print(f"sft windows without pairs/augmentation: {plain:.1f} windows/s")
    if args.reuse_batches > 0:
        reuse_comparison(dataclasses.replace(config, augment=False), args.eval_split or args.split, args.reuse_batches,
                         args.reuse_rounds)
    reader_scaling(config, args.batches)
    if args.startup_episodes > 0:
        startup_scaling(args.startup_episodes)
    if args.generation_episodes > 0:
        steps = generation_rate(args.generation_episodes)
        if steps is not None:
            print(f"generation: {steps:.1f} steps/s (Meta-World tiny, {args.generation_episodes} episodes, "
                  "rendering all cameras, 2 workers)")


if __name__ == "__main__":
    main()
