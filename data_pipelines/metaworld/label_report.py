"""Measures the label quality numbers quoted in README.md (no rendering).

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python -m data_pipelines.metaworld.label_report \
        [--nominal 9] [--per_type 6] [--seed 123]

For each monitor task: agreement of state-derived phases with the mirrored expert branches on
nominal runs, and for each failure type how many episodes succeeded / carry failure labels
and how far the counterfactual failure onset lies from the step the fault took effect.
"""

from __future__ import annotations

import argparse
import collections
import json
import time
import warnings

import numpy as np

from data_pipelines.metaworld import generate, rollout
from data_pipelines.metaworld.tasks import MONITOR_TASKS, get_task


def label_report(nominal: int = 9, per_type: int = 6, seed: int = 123) -> dict:
    """Returns {'agreement': {task: fraction, 'overall': ...}, 'failures': {task: {type: ...}}}."""
    agree, total = collections.Counter(), collections.Counter()
    failures: dict = collections.defaultdict(dict)
    for task in MONITOR_TASKS:
        task_env = rollout.TaskEnv(get_task(task))
        for i in range(nominal):
            spec = rollout.EpisodeSpec(f"{task}-{i}", task,
                                       generate.episode_seed(seed, "test", task, i),
                                       action_repeat=1 + i % 3, labelled=True)
            episode, info = rollout.run_episode(spec, task_env)
            agree[task] += int(np.sum(info["expert_phase"] == episode.phase))
            total[task] += episode.num_steps
        for failure in ("transient",) + get_task(task).failures:
            successes, labelled, offsets = 0, 0, []
            for i in range(per_type):
                spec = rollout.EpisodeSpec(
                    f"{task}-{failure}-{i}", task,
                    generate.episode_seed(seed + 1, "test", task, 100 + i),
                    failure_type=failure, action_repeat=1 + i % 3, labelled=True)
                episode, info = rollout.run_episode(spec, task_env)
                successes += int(episode.success)
                if episode.failure.any():
                    labelled += 1
                    fault_step = info["fault_onset"]
                    if failure in ("drop", "arm_stall", "knocked_away") and fault_step is not None:
                        onset = int(np.argmax(episode.failure))
                        offsets.append(onset - fault_step / episode.action_repeat)
            failures[task][failure] = {
                "episodes": per_type, "succeeded": successes, "failure_labelled": labelled,
                "onset_minus_fault_mean": round(float(np.mean(offsets)), 2) if offsets else None,
                "onset_minus_fault_max_abs": (round(float(np.max(np.abs(offsets))), 2)
                                              if offsets else None)}
    agreement = {task: round(agree[task] / total[task], 3) for task in MONITOR_TASKS}
    agreement["overall"] = round(sum(agree.values()) / sum(total.values()), 3)
    return {"agreement": agreement, "agreement_steps": sum(total.values()), "failures": failures}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--nominal", type=int, default=9)
    parser.add_argument("--per_type", type=int, default=6)
    parser.add_argument("--seed", type=int, default=123)
    args = parser.parse_args()
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    start = time.perf_counter()
    report = label_report(args.nominal, args.per_type, args.seed)
    report["seconds"] = round(time.perf_counter() - start, 1)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
