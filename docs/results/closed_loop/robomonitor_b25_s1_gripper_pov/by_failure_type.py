"""Failure events detected, per task and injected failure type, from closed-loop runs' table2.json.

    python by_failure_type.py TABLE2_JSON [TABLE2_JSON ...]

Two Markdown tables, a column per run. The first: "detected/events" of the rmjax row per (task,
failure type), then per task the trials the monitor declared complete while the task was not
(false completions). The second: the rmjax row's false recovery triggers per (task, injected
fault), "triggers (trials with one)"; the fault "none" holds the fault-free trials, the others
alarms while no failure event was under way: before the fault, or after one the nominal chain
absorbs.
"""

import collections
import json
import sys
from typing import NamedTuple


class RunCounts(NamedTuple):
    """One run's rmjax row: (task, failure type) -> [detected, events]; task -> false completions;
    (task, failure type) -> [false triggers, trials with one]."""

    events: dict
    false_completions: dict
    false_triggers: dict


def counts(table2_path: str) -> RunCounts:
    """The counts of one run's table2.json."""
    events = collections.defaultdict(lambda: [0, 0])
    false_triggers = collections.defaultdict(lambda: [0, 0])
    with open(table2_path) as file:
        table = json.load(file)
    for trial in table["trials"]:
        if trial["row"] != "rmjax":
            continue
        triggers = false_triggers[(trial["task"], trial["failure_type"])]
        triggers[0] += len(trial["false_alarms"])
        triggers[1] += bool(trial["false_alarms"])
        for event in trial["events"]:
            cell = events[(trial["task"], trial["failure_type"])]
            cell[0] += event["detected_at"] is not None
            cell[1] += 1
    false_completions = {task: rows["rmjax"]["false_completions"] for task, rows in table["per_task"].items()}
    return RunCounts(events, false_completions, false_triggers)


def main(table2_paths: list[str]) -> None:
    runs = [counts(path) for path in table2_paths]
    keys = sorted(set().union(*(run.events for run in runs)))
    print("| task | failure type | " + " | ".join(table2_paths) + " |")
    print("|---|---|" + "---|" * len(table2_paths))
    for key in keys:
        cells = [f"{run.events[key][0]}/{run.events[key][1]}" if key in run.events else "-" for run in runs]
        print(f"| {key[0]} | {key[1]} | " + " | ".join(cells) + " |")
    for task in sorted({task for task, _ in keys}):
        print(f"| {task} | false completions | " + " | ".join(str(run.false_completions[task]) for run in runs) + " |")
    print()
    print("| task | injected fault | " + " | ".join(table2_paths) + " |")
    print("|---|---|" + "---|" * len(table2_paths))
    for key in sorted(set().union(*(run.false_triggers for run in runs))):
        cells = [f"{run.false_triggers[key][0]} ({run.false_triggers[key][1]})" if key in run.false_triggers else "-"
                 for run in runs]
        print(f"| {key[0]} | {key[1]} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
