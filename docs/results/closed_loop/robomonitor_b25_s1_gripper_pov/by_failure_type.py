"""Failure events detected, per task and injected failure type, from closed-loop runs' table2.json.

    python by_failure_type.py TABLE2_JSON [TABLE2_JSON ...]

One Markdown table, a column per run: "detected/events" per (task, failure type), and per
task the trials the monitor declared complete while the task was not (false completions).
"""

import collections
import json
import sys


def counts(table2: str) -> tuple[dict, dict]:
    """(task, failure type) -> [detected, events]; task -> false completions (rmjax rows)."""
    events, false_done = collections.defaultdict(lambda: [0, 0]), collections.Counter()
    with open(table2) as file:
        table = json.load(file)
    for trial in table["trials"]:
        if trial["row"] != "rmjax":
            continue
        for event in trial["events"]:
            cell = events[(trial["task"], trial["failure_type"])]
            cell[0] += event["detected_at"] is not None
            cell[1] += 1
    for task, rows in table["per_task"].items():
        false_done[task] = rows["rmjax"]["false_completions"]
    return events, false_done


def main(journals: list[str]) -> None:
    tables = [counts(table2) for table2 in journals]
    keys = sorted(set().union(*(table[0] for table in tables)))
    print("| task | failure type | " + " | ".join(journals) + " |")
    print("|---|---|" + "---|" * len(journals))
    for task, kind in keys:
        cells = [f"{t[0][(task, kind)][0]}/{t[0][(task, kind)][1]}" if (task, kind) in t[0] else "-" for t in tables]
        print(f"| {task} | {kind} | " + " | ".join(cells) + " |")
    for task in sorted({task for task, _ in keys}):
        print(f"| {task} | false completions | " + " | ".join(str(t[1][task]) for t in tables) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
