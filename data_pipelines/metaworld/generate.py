"""Generates the labelled Meta-World benchmark as RLDS datasets (CLI and `generate_corpus`).

    MUJOCO_GL=egl python -m data_pipelines.metaworld.generate --preset tiny --out /tmp/mw

writes, under --out, one RLDS dataset per corpus (each `tfds.builder_from_directory`-readable,
with `dataset_statistics.json` beside the data):

  pretrain/1.0.0  unlabelled, 12 tasks (10 in `tiny`): video, state, actions; no labels.
  monitor/1.0.0   labelled, 4 tasks; split `train` (nested label budgets listed in
                  `label_budgets.json`, e.g. 13 and 25 episodes per task) and `validation`
                  (checkpoint selection).
  test/1.0.0      labelled held-out benchmark: nominal runs, every failure type, transient
                  faults, control rates 80/40/26.7 Hz (action repeat 1-3).
  calibration/1.0.0  labelled nominal runs (and transient faults) of the 4 monitor tasks, split
                  `calibration`: held out from every other choice, they set the candidate
                  alarms' split-conformal thresholds (`launch.calibrate --conformal_data`).
  chain/1.0.0     labelled skill-chain episodes of the 4 monitor tasks (`--corpora chain`, not
                  built by default): the closed loop's skills play each task under its
                  recoverable faults (`closed_loop.py`), without a monitor (open loop: the chain
                  runs on past a failure) or with the simulator's truth as one (oracle:
                  recoveries), labelled as the loop scores them; splits `train` (nested label
                  budgets) and `validation`. Seeds are the corpus's own, not any Table II seed's.

and `generation_report.json` (counts, steps/s, phase agreement with the expert's branches, each
corpus's content digests, `rmjax.data.fingerprint`, to compare with another machine's build; a
later build of other corpora into the same directory, e.g. `--corpora calibration`, adds to it).
Episodes are a pure function of (preset, --seed): the same seed gives identical arrays with
any number of workers. Presets: `tiny` (64 px, ~1,000 frames, under 2 minutes on 2 cores) and
`paper` (128 px, 100 labelled + 40 validation + 66 test + 80 calibration episodes, 240
pre-training episodes).
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import dataclasses
import json
import logging
import multiprocessing
import multiprocessing.util
import os
import time
import warnings
from collections.abc import Iterable, Iterator, Sequence

import numpy as np
import tqdm

from data_pipelines.metaworld import closed_loop
from data_pipelines.metaworld import render
from data_pipelines.metaworld import rollout
from data_pipelines.metaworld import skills
from data_pipelines.metaworld.tasks import MONITOR_TASKS, PRETRAIN_TASKS, TASKS, get_task
from rmjax.data import schema
from rmjax.data.fingerprint import load_fingerprint
from rmjax.evaluation import calibration as calibration_lib
from rmjax.orchestrator import graph as graph_lib

render.ensure_headless_gl()

CORPORA = ("pretrain", "monitor", "test", "calibration", "chain")
DEFAULT_CORPORA = CORPORA[:4]   # the benchmark; the chain corpus is built on request
CALIBRATION_SPLIT = "calibration"
REPORT_FILE = "generation_report.json"


@dataclasses.dataclass(frozen=True)
class Preset:
    """Sizes of one benchmark build.

    Attributes:
      image_size: default square image size (pixels).
      pretrain_tasks, pretrain_per_task: pre-training corpus.
      pretrain_validation_tasks: the first n pre-training tasks contribute one held-out
        episode each to the pre-training corpus's ``validation`` split (the eval loss).
      budgets: nested per-task label budgets of the monitor train split (small to large).
      validation_per_task: monitor validation episodes per task (``_validation_mix``).
      test_per_task: held-out test episodes per monitor task.
      calibration_per_task: nominal (and transient-fault) episodes per monitor task of the
        calibration corpus (``_calibration_mix``; 0: no calibration corpus).
      post_success_steps: recorded steps kept after the first success.
      post_failure_steps: recorded steps kept after a failure onset.
      pretrain_action_repeats: control rates cycled through in pre-training.
      labelled_action_repeats: control rates cycled through in the labelled corpora.
      chain_budgets: nested per-task label budgets of the chain corpus's train split (its
        largest is the number of train episodes per task; empty: no chain corpus).
      chain_validation_per_task: chain validation episodes per task.
      chain_action_repeat: the chain corpus's control rate (`launch.closed_loop`'s default).
    """

    image_size: int
    pretrain_tasks: tuple[str, ...]
    pretrain_per_task: int
    budgets: tuple[int, ...]
    validation_per_task: int
    test_per_task: dict[str, int]
    post_success_steps: int
    post_failure_steps: int
    calibration_per_task: int = 0
    pretrain_validation_tasks: int = 2
    pretrain_action_repeats: tuple[int, ...] = (1, 2, 3)
    labelled_action_repeats: tuple[int, ...] = (1, 2, 3)
    chain_budgets: tuple[int, ...] = ()
    chain_validation_per_task: int = 0
    chain_action_repeat: int = 2


PRESETS = {
    "tiny": Preset(image_size=64, pretrain_tasks=PRETRAIN_TASKS[:10], pretrain_per_task=1,
                   budgets=(1, 2), validation_per_task=3,
                   test_per_task={t: 3 for t in MONITOR_TASKS}, calibration_per_task=2,
                   post_success_steps=4, post_failure_steps=12, pretrain_action_repeats=(3,),
                   labelled_action_repeats=(2, 3), chain_budgets=(1, 2), chain_validation_per_task=1),
    # ./demo.sh: the tiny image size and control rates with enough labelled episodes per task
    # (12; tiny has 2) for the monitor to learn phases and failures within its ~20 min.
    "demo": Preset(image_size=64, pretrain_tasks=PRETRAIN_TASKS, pretrain_per_task=3,
                   budgets=(6, 12), validation_per_task=6,
                   test_per_task={t: 6 for t in MONITOR_TASKS}, post_success_steps=4,
                   post_failure_steps=12, pretrain_action_repeats=(3,),
                   labelled_action_repeats=(2, 3)),
    "paper": Preset(image_size=128, pretrain_tasks=PRETRAIN_TASKS, pretrain_per_task=20,
                    budgets=(13, 25), validation_per_task=10,
                    test_per_task={"pick-place": 17, "peg-insert-side": 17, "push": 16,
                                   "button-press-topdown": 16},
                    calibration_per_task=20, post_success_steps=8, post_failure_steps=24,
                    pretrain_validation_tasks=len(PRETRAIN_TASKS), chain_budgets=(13, 25, 50),
                    chain_validation_per_task=10),
}

_CORPUS_CODES = {"pretrain": 0, "monitor": 1, "validation": 2, "test": 3, "pretrain_validation": 4,
                 "calibration": 5, "chain": 6, "chain_validation": 7}
CHAIN_ROWS = ("open_loop", "oracle", "silent", "oracle_hold")   # how a chain episode can be played (ChainSpec.row)
DEFAULT_CHAIN_ROWS = CHAIN_ROWS[:2]   # the rows the chain corpus plays unless asked (--chain_rows)
# The rows whose graph holds a finished last skill to its time-out (no completion confirmed); their
# episodes keep that whole hold (the time-out a monitored graph waits for the monitor to confirm
# completion), where the benchmark's end 8 steps after success.
HOLDING_ROWS = ("silent", "oracle_hold")
HOLD_POST_SUCCESS_STEPS = skills.SKILL_TIMEOUT_STEPS


@dataclasses.dataclass(frozen=True)
class ChainSpec:
    """One skill-chain episode of the chain corpus: a closed-loop trial played and recorded.

    Attributes:
      episode_id: unique id within its dataset.
      task: a monitor task (`skills.GRAPHS`).
      index, seed: the trial's index and seed (`closed_loop.TrialSetup`; layout, fault plan, noise).
      failure_type: 'none' or one of the task's failure types (`closed_loop.trial_fault`).
      row: 'open_loop' (the chain without a monitor: each skill's end starts the next), 'oracle'
        (the simulator's truth as the monitor: alarms at the truth, recoveries), 'silent' (a
        monitor that confirms nothing, `closed_loop.SilentMonitor`: every finished skill held to
        its time-out, as in the loop while the monitor misses an edge or the completion) or
        'oracle_hold' (the oracle without the completion: its phases and alarms, but a finished
        last skill held to its time-out, as in the loop while the monitor does not yet confirm
        that the task is done).
      action_repeat: simulator steps per control step.
      post_success_steps: recorded steps kept after the first success (``chain_episode``).
    """

    episode_id: str
    task: str
    index: int
    seed: int
    failure_type: str
    row: str
    action_repeat: int = 2
    post_success_steps: int = 8

    def __post_init__(self):
        allowed = ("none",) + get_task(self.task).failures
        if self.failure_type not in allowed:
            raise ValueError(f"chain episode {self.episode_id}: failure {self.failure_type!r} does not apply to "
                             f"task {self.task!r} (allowed: {allowed})")
        if self.row not in CHAIN_ROWS:
            raise ValueError(f"chain episode {self.episode_id}: row {self.row!r} not in {CHAIN_ROWS}")

    @property
    def setup(self) -> closed_loop.TrialSetup:
        return closed_loop.TrialSetup(self.task, self.index, self.seed, self.failure_type)


# The oracle row's alarm: the truth it is shown is 0 or 1, so any threshold in between.
ORACLE_ALARM = calibration_lib.AlarmRule(threshold=0.5)
_TASK_CODES = {name: i for i, name in enumerate(sorted(TASKS))}


def episode_seed(base_seed: int, corpus: str, task: str, index: int) -> int:
    """Seed of one episode: distinct per (seed, corpus, task, index), so layouts differ
    between the pre-training, monitor and test corpora."""
    state = np.random.SeedSequence([base_seed, _CORPUS_CODES[corpus], _TASK_CODES[task], index])
    return int(state.generate_state(1)[0] & 0x7FFFFFFF)


def _train_mix(index: int, failures: Sequence[str]) -> str:
    """Failure type of the index-th labelled train episode of a task.

    Every prefix is stratified (so a small budget holds failures too): half nominal, 3/8
    failures cycling through the task's types, 1/8 transient.
    """
    def is_failure(i):
        return i % 2 == 1 and i % 8 != 3

    if index % 2 == 0:
        return "none"
    if index % 8 == 3:
        return "transient"
    return failures[sum(map(is_failure, range(index))) % len(failures)]


def _validation_mix(index: int, failures: Sequence[str]) -> str:
    """Failure type of the index-th validation episode of a task: a transient fault first, then
    failures and nominal runs alternating (failures cycling through the task's types).

    The validation split chooses the alarm's threshold and debounce, so it needs failure
    episodes to measure recall and nominal ones to bound false alarms; 10 per task give 5
    failures (every type), 4 nominal runs and 1 transient.
    """
    if index == 0:
        return "transient"
    if index % 2 == 1:
        return failures[(index // 2) % len(failures)]
    return "none"


def _calibration_mix(index: int) -> str:
    """Failure type of the index-th calibration episode of a task: nominal runs, every 4th a
    transient fault the expert absorbs (nominal too: no failure label), as a deployed robot's
    good runs include them. Only nominal episodes: the split bounds false alarms, it does not
    measure recall."""
    return "transient" if index % 4 == 3 else "none"


def _test_mix(task_index: int, count: int, failures: Sequence[str]) -> list[str]:
    """Failure types of a task's test episodes: nominal runs, every failure type, transients,
    then nominal/failures again. With 3 episodes: nominal + two failure types, rotated per task
    so that the 4 tasks together cover all types."""
    shift = task_index % len(failures)
    rotated = list(failures[shift:]) + list(failures[:shift])
    if count <= 3:
        return (["none"] + rotated)[:count]
    order = ["none"] * 3 + rotated + ["transient"] * 2
    refill = ["none"] + rotated
    while len(order) < count:
        order.append(refill[(len(order) - 3) % len(refill)])
    return order[:count]


def plan_corpora(preset: str | Preset, seed: int = 0,
                 chain_rows: Sequence[str] = DEFAULT_CHAIN_ROWS) -> dict[str, dict[str, list[rollout.EpisodeSpec]]]:
    """corpus -> split -> episode specs (deterministic for a seed); ``chain_rows``: the rows the
    chain corpus's episodes are played in, in turn (distinct names of CHAIN_ROWS)."""
    cfg = PRESETS[preset] if isinstance(preset, str) else preset
    chain_rows = tuple(chain_rows)
    if not chain_rows or len(set(chain_rows)) != len(chain_rows) or not set(chain_rows) <= set(CHAIN_ROWS):
        raise ValueError(f"chain rows {chain_rows}: need distinct names from {CHAIN_ROWS}")
    post = cfg.post_success_steps
    repeats = cfg.labelled_action_repeats
    plans: dict[str, dict[str, list[rollout.EpisodeSpec]]] = {}

    def unlabelled(corpus, task, i):
        pretrain_repeats = cfg.pretrain_action_repeats
        return rollout.EpisodeSpec(
            f"{task}-{corpus}-{i:03d}", task, episode_seed(seed, corpus, task, i),
            failure_type="action_noise" if i % 4 == 3 else "none",
            action_repeat=pretrain_repeats[i % len(pretrain_repeats)],
            post_success_steps=post)

    pretrain = [unlabelled("pretrain", task, i)
                for task in cfg.pretrain_tasks for i in range(cfg.pretrain_per_task)]
    pretrain_validation = [unlabelled("pretrain_validation", task, 0)
                           for task in cfg.pretrain_tasks[:cfg.pretrain_validation_tasks]]
    plans["pretrain"] = {"train": pretrain, "validation": pretrain_validation}

    def labelled(corpus, task, i, failure):
        return rollout.EpisodeSpec(f"{task}-{corpus}-{i:03d}", task,
                                   episode_seed(seed, corpus, task, i), failure_type=failure,
                                   action_repeat=repeats[i % len(repeats)], labelled=True,
                                   post_success_steps=post,
                                   post_failure_steps=cfg.post_failure_steps)

    train, validation, test, held_out_nominal = [], [], [], []
    for task_index, task in enumerate(MONITOR_TASKS):
        failures = get_task(task).failures
        for i in range(cfg.budgets[-1]):
            train.append(labelled("monitor", task, i, _train_mix(i, failures)))
        for i in range(cfg.validation_per_task):
            validation.append(labelled("validation", task, i, _validation_mix(i, failures)))
        for i, failure in enumerate(_test_mix(task_index, cfg.test_per_task[task], failures)):
            test.append(labelled("test", task, i, failure))
        for i in range(cfg.calibration_per_task):
            held_out_nominal.append(labelled("calibration", task, i, _calibration_mix(i)))
    plans["monitor"] = {"train": train, "validation": validation}
    plans["test"] = {"test": test}
    plans["calibration"] = {CALIBRATION_SPLIT: held_out_nominal}
    plans["chain"] = _chain_plan(cfg, seed, chain_rows)
    return plans


def _chain_mix(index: int, failures: Sequence[str], rows: Sequence[str]) -> tuple[str, str]:
    """(failure type, row) of the index-th chain episode of a task: every kind ('none' and the
    task's failure types) in turn, each played in every one of ``rows`` (e.g. open loop, then by
    the oracle), so every prefix of a task's episodes holds all rows of the same kinds."""
    kinds = ("none",) + tuple(failures)
    return kinds[(index // len(rows)) % len(kinds)], rows[index % len(rows)]


def _chain_plan(cfg: Preset, seed: int, rows: Sequence[str]) -> dict[str, list[ChainSpec]]:
    """Split -> the chain corpus's episodes (empty without ``cfg.chain_budgets``)."""
    per_split = {"train": (cfg.chain_budgets[-1] if cfg.chain_budgets else 0, "chain"),
                 "validation": (cfg.chain_validation_per_task if cfg.chain_budgets else 0, "chain_validation")}
    plan = {}
    for split, (count, code) in per_split.items():
        plan[split] = []
        for task in MONITOR_TASKS:
            for i in range(count):
                failure, row = _chain_mix(i, get_task(task).failures, rows)
                post = HOLD_POST_SUCCESS_STEPS if row in HOLDING_ROWS else cfg.post_success_steps
                plan[split].append(ChainSpec(f"{task}-{code}-{i:03d}-{row}", task, i,
                                             episode_seed(seed, code, task, i), failure, row,
                                             cfg.chain_action_repeat, post))
    return plan


def _rows(plan: dict[str, list[ChainSpec]]) -> list[str]:
    """The rows a chain corpus's plan plays, in the order they first appear."""
    return list(dict.fromkeys(spec.row for specs in plan.values() for spec in specs))


def label_budgets(budgets: Sequence[int], train: Sequence[rollout.EpisodeSpec | ChainSpec]) -> dict[str, list[str]]:
    """Budget name (episodes per task) -> episode ids: the first n train episodes of each task
    (so every smaller budget lies inside every larger one)."""
    per_task = collections.defaultdict(list)
    for spec in train:
        per_task[spec.task].append(spec.episode_id)
    return {str(n): [i for ids in per_task.values() for i in ids[:n]] for n in budgets}


# --- episode workers ---------------------------------------------------------------------

_WORKER: dict = {}


def _worker_init(cameras: tuple[str, ...], image_size: int) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    render.ensure_headless_gl()
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    _WORKER.clear()
    _WORKER.update(cameras=cameras, image_size=image_size, envs={}, worlds={})
    # Close the EGL renderers when a pool worker exits (atexit does not run there).
    multiprocessing.util.Finalize(None, _close_worker, exitpriority=10)


def _episode(spec: rollout.EpisodeSpec | ChainSpec) -> tuple[schema.Episode, dict]:
    if isinstance(spec, ChainSpec):
        return _chain_episode(spec)
    envs = _WORKER["envs"]
    if spec.task not in envs:
        task_env = rollout.TaskEnv(get_task(spec.task))
        envs[spec.task] = (task_env, render.CameraRig(task_env.model, task_env.data,
                                                      _WORKER["cameras"], _WORKER["image_size"]))
    task_env, rig = envs[spec.task]
    episode, info = rollout.run_episode(spec, task_env, rig)
    if "expert_phase" in info:
        nominal = spec.failure_type == "none"
        info["agree"] = (int(np.sum(info.pop("expert_phase") == episode.phase)) if nominal else 0,
                         episode.num_steps if nominal else 0)
    return episode, info


def _chain_episode(spec: ChainSpec) -> tuple[schema.Episode, dict]:
    worlds = _WORKER["worlds"]
    key = (spec.task, spec.action_repeat)
    if key not in worlds:
        worlds[key] = closed_loop.World(get_task(spec.task), _WORKER["cameras"], _WORKER["image_size"],
                                        spec.action_repeat)
    trial = closed_loop.run_trial(worlds[key], spec.setup, spec.row, *_chain_watchers(spec.row), record=True)
    return closed_loop.chain_episode(trial, spec.episode_id, spec.post_success_steps), {}


def _chain_watchers(row: str) -> tuple[closed_loop.Monitor | None, graph_lib.Alarm | None]:
    """(monitor, alarm) a chain row's trial is played with (``ChainSpec.row``)."""
    if row in closed_loop.ORACLE_ROWS:
        return None, calibration_lib.AlarmState(ORACLE_ALARM)
    if row == "silent":
        return closed_loop.SilentMonitor(), graph_lib.ShadowAlarm()
    return None, None


def _close_worker() -> None:
    for _, rig in _WORKER.get("envs", {}).values():
        rig.close()
    for world in _WORKER.get("worlds", {}).values():
        world.close()
    _WORKER.clear()


def iter_episodes(specs: Sequence[rollout.EpisodeSpec],
                  pool: concurrent.futures.Executor | None = None) -> Iterator[tuple[schema.Episode, dict]]:
    """Yields (episode, info) for each spec, in order: in `pool` (initialised with
    `_worker_init`), or in-process when `pool` is None (after `_worker_init` here)."""
    if pool is None:
        yield from map(_episode, specs)
    else:
        yield from pool.map(_episode, specs)


class _Progress:
    """tqdm bar over episodes with the frames/s rate; accumulates the report numbers."""

    def __init__(self, total: int):
        self.bar = tqdm.tqdm(total=total, desc="episodes", unit="ep", dynamic_ncols=True)
        self.start = time.perf_counter()
        self.frames = 0
        self.agree = np.zeros(2, np.int64)
        self.per_corpus = collections.defaultdict(lambda: collections.Counter())

    def update(self, corpus: str, episode: schema.Episode, info: dict) -> None:
        self.frames += episode.num_steps
        self.agree += info.get("agree", (0, 0))
        counts = self.per_corpus[corpus]
        counts["episodes"] += 1
        counts["steps"] += episode.num_steps
        counts["successes"] += int(episode.success)
        counts[f"failure_type/{episode.failure_type}"] += 1
        counts[f"action_repeat/{episode.action_repeat}"] += 1
        if episode.labelled:
            counts["failure_steps"] += int(episode.failure.sum())
        self.bar.update(1)
        self.bar.set_postfix(steps_per_s=f"{self.steps_per_second:.1f}")

    @property
    def steps_per_second(self) -> float:
        return self.frames / max(time.perf_counter() - self.start, 1e-9)


def generate_corpus(out_dir: str, preset: str = "tiny", *, image_size: int | None = None,
                    cameras: Sequence[str] = render.DEFAULT_CAMERAS, workers: int = 2,
                    seed: int = 0, corpora: Sequence[str] = DEFAULT_CORPORA, write: bool = True,
                    plans: dict | None = None, chain_rows: Sequence[str] = DEFAULT_CHAIN_ROWS) -> dict:
    """Generates (and, with `write`, writes as RLDS under `out_dir`) the benchmark corpora.

    Args:
      out_dir: parent directory; corpus `c` lands in `out_dir/c/1.0.0`.
      preset: 'tiny', 'demo' or 'paper' (see PRESETS).
      image_size: square image size (default: the preset's).
      cameras: camera names (render.KNOWN_CAMERAS).
      workers: processes (spawn); 1 runs in this process.
      seed: base seed; the arrays are a pure function of (preset, seed).
      corpora: subset of CORPORA to build (default: the benchmark's, DEFAULT_CORPORA; one whose
        plan holds no episode, e.g. the calibration corpus of a preset without one, is skipped).
      write: False only simulates and renders (benchmarks).
      plans: override `plan_corpora(preset, seed, chain_rows)` (e.g. a slice of it).
      chain_rows: the rows the chain corpus is played in (`plan_corpora`).

    With workers > 1 the episodes run in spawned processes: call this from under
    `if __name__ == "__main__":` in scripts.

    Returns:
      The report (also written to `out_dir/generation_report.json` when writing): dataset
      paths, counts per corpus, frames, seconds, steps/s (frames with all cameras rendered),
      and the agreement of state-derived phases with the expert's branches on nominal runs.
      Writing into a directory whose report names other corpora of the same build (preset,
      seed, image size, cameras) keeps their paths and counts (``merge_report``); one of
      another build is a ValueError (its corpora would not be one benchmark).
    """
    # Lazy: TensorFlow (datasets) is only needed to write, and every spawned worker imports this module.
    from data_pipelines.rlds_writer import write_rlds_dataset
    from rmjax.data.budgets import write_budget_manifest

    cameras = render.check_cameras(cameras)
    unknown = set(corpora) - set(CORPORA)
    if unknown:
        raise ValueError(f"unknown corpora {sorted(unknown)}; choose from {CORPORA}")
    cfg = PRESETS[preset]
    image_size = image_size or cfg.image_size
    plans = plans or plan_corpora(preset, seed, chain_rows)
    empty = [c for c in corpora if not any(plans.get(c, {}).values())]
    if empty:
        logging.info("corpora %s: no episodes in preset %r, not built", empty, preset)
    corpora = [c for c in corpora if c not in empty]
    total = sum(len(specs) for c in corpora for specs in plans[c].values())
    progress = _Progress(total)
    report = {"preset": preset, "seed": seed, "image_size": image_size, "cameras": list(cameras),
              "workers": workers, "corpora_built": list(corpora), "datasets": {}, "fingerprints": {}}
    earlier = _earlier_report(out_dir, report) if write else None

    # An executor, not multiprocessing.Pool: a worker that dies (killed, out of memory, a crash in
    # MuJoCo's renderer) or fails to start breaks it with an error, where a Pool waits forever.
    pool = None
    if workers > 1:
        pool = concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init, initargs=(cameras, image_size))
    else:
        _worker_init(cameras, image_size)
    finished = False
    try:
        for corpus in corpora:
            def split_episodes(specs, corpus=corpus) -> Iterable[schema.Episode]:
                for episode, info in iter_episodes(specs, pool):
                    progress.update(corpus, episode, info)
                    yield episode

            splits = {name: split_episodes(specs) for name, specs in plans[corpus].items()}
            if not write:
                for episodes in splits.values():
                    collections.deque(episodes, maxlen=0)
                continue
            rows_note = f", rows {', '.join(_rows(plans[corpus]))}" if corpus == "chain" else ""
            path = write_rlds_dataset(
                out_dir, splits=splits, name=corpus, cameras=cameras, image_size=image_size,
                state_dim=rollout.STATE_DIM, action_dim=rollout.ACTION_DIM,
                labelled=corpus != "pretrain", overwrite=True,
                description=f"rmjax Meta-World benchmark, corpus {corpus!r} (preset {preset}{rows_note})")
            budget_sizes = {"monitor": cfg.budgets, "chain": cfg.chain_budgets}.get(corpus)
            if budget_sizes:
                budgets = label_budgets(budget_sizes, plans[corpus]["train"])
                write_budget_manifest(path, budgets, nested=list(budgets))
            report["datasets"][corpus] = path
            report["fingerprints"][corpus] = load_fingerprint(path)["digest"]
        finished = True
    except concurrent.futures.process.BrokenProcessPool as error:
        raise RuntimeError(
            f"an episode worker died after {progress.bar.n} of {total} episodes (killed, out of memory, or "
            f"a crash in the simulator or renderer) while building corpus {corpus!r} under {out_dir}: "
            "that corpus is incomplete, build it again") from error
    finally:
        if pool is not None:
            # on an error the queued episodes are dropped, not played to the end
            pool.shutdown(wait=finished, cancel_futures=not finished)
        else:
            _close_worker()
        progress.bar.close()

    seconds = time.perf_counter() - progress.start
    report.update(
        episodes={c: dict(v) for c, v in progress.per_corpus.items()},
        frames=progress.frames, seconds=round(seconds, 2),
        steps_per_second=round(progress.frames / seconds, 2),
        phase_agreement_nominal=(round(float(progress.agree[0] / progress.agree[1]), 4)
                                 if progress.agree[1] else None),
        phase_agreement_steps=int(progress.agree[1]))
    if write:
        report = merge_report(earlier, report) if earlier else report
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, REPORT_FILE), "w") as f:
            json.dump(report, f, indent=1)
    logging.info("generation report: %s", json.dumps(report))
    return report


BUILD_KEYS = ("preset", "seed", "image_size", "cameras")


def _earlier_report(out_dir: str, report: dict) -> dict | None:
    """The report of an earlier build into ``out_dir`` (None without one); a ValueError naming
    the differing keys when it was another build (``BUILD_KEYS``)."""
    path = os.path.join(out_dir, REPORT_FILE)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        earlier = json.load(f)
    differ = {key: (earlier.get(key), report[key]) for key in BUILD_KEYS if earlier.get(key) != report[key]}
    if differ:
        shown = ", ".join(f"{key}: {there!r} there, {here!r} here" for key, (there, here) in differ.items())
        raise ValueError(f"{path} is of another build ({shown}): its corpora and these would not be one "
                         "benchmark; choose another --out")
    return earlier


def merge_report(earlier: dict, report: dict) -> dict:
    """``report`` with the dataset paths, digests and episode counts of ``earlier``'s other corpora; its
    timing and agreement fields stay this build's (of ``corpora_built``)."""
    return dict(report, **{key: {**earlier.get(key, {}), **report[key]}
                           for key in ("datasets", "fingerprints", "episodes")})


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--image_size", type=int, default=None,
                        help="square image size (default: 64 for tiny, 128 for paper)")
    parser.add_argument("--cameras", default=",".join(render.DEFAULT_CAMERAS),
                        help=f"comma-separated, from {','.join(render.KNOWN_CAMERAS)}")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--corpora", default=",".join(DEFAULT_CORPORA),
                        help=f"comma-separated, from {','.join(CORPORA)} (chain: on request only)")
    parser.add_argument("--chain_rows", default=",".join(DEFAULT_CHAIN_ROWS),
                        help=f"comma-separated, from {','.join(CHAIN_ROWS)}: how the chain corpus's trials are played")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    report = generate_corpus(args.out, args.preset, image_size=args.image_size,
                             cameras=tuple(args.cameras.split(",")), workers=args.workers,
                             seed=args.seed, corpora=tuple(args.corpora.split(",")),
                             chain_rows=tuple(args.chain_rows.split(",")))
    print(json.dumps({k: report[k] for k in ("frames", "seconds", "steps_per_second",
                                              "phase_agreement_nominal", "datasets")}, indent=1))
    return report


if __name__ == "__main__":
    main()
