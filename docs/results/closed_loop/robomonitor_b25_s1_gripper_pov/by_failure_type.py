"""Failure events detected, per task and injected failure type, from closed-loop runs' table2.json.

    python by_failure_type.py TABLE2_JSON [TABLE2_JSON ...]

One Markdown table, a column per run: "detected/events" of the rmjax row per (task, failure
type), then per task the trials the monitor declared complete while the task was not (false
completions).
"""

import collections
import json
import sys


def counts(table2_path: str) -> tuple[dict, dict]:
    """(task, failure type) -> [detected, events]; task -> false completions (the rmjax row)."""
    events = collections.defaultdict(lambda: [0, 0])
    with open(table2_path) as file:
        table = json.load(file)
    for trial in table["trials"]:
        if trial["row"] != "rmjax":
            continue
        for event in trial["events"]:
            cell = events[(trial["task"], trial["failure_type"])]
            cell[0] += event["detected_at"] is not None
            cell[1] += 1
    false_completions = {task: rows["rmjax"]["false_completions"] for task, rows in table["per_task"].items()}
    return events, false_completions


def main(table2_paths: list[str]) -> None:
    runs = [counts(path) for path in table2_paths]
    keys = sorted(set().union(*(events for events, _ in runs)))
    print("| task | failure type | " + " | ".join(table2_paths) + " |")
    print("|---|---|" + "---|" * len(table2_paths))
    for key in keys:
        cells = [f"{events[key][0]}/{events[key][1]}" if key in events else "-" for events, _ in runs]
        print(f"| {key[0]} | {key[1]} | " + " | ".join(cells) + " |")
    for task in sorted({task for task, _ in keys}):
        print(f"| {task} | false completions | " + " | ".join(str(done[task]) for _, done in runs) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
