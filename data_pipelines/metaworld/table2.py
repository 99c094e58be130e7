"""Table II over closed-loop Meta-World trials: rows on the same seeds, JSON / Markdown, filmstrips.

`run_table` plays every `closed_loop.TrialSetup` once per row (open_loop, rmjax, oracle; or
shadow: the rmjax monitor drives the graph but its alarms are never acted on, for calibrating
an operating point on trials), prints one progress line per trial, scores them
(`rmjax.orchestrator.scoring`) and writes::

  OUT/table2.json   {"rows": {row: {failure_events, failures_detected, false_recovery_triggers,
                    recovery_success, task_completion, false_completions, trials[, latency_p50_ms, latency_p95_ms,
                    control_period_ms]}}, "per_task": {task: {row: counts}},
                    "incidents": {row: [{trial, failure_type, kind: missed | false_trigger, step, sim_phase[,
                                         after_success (a false trigger once the simulator had reported the
                                         task done), raised_by]}]},
                    "trials": [one summary per trial and row], "planned_trials": N, "settings": {...}}
  OUT/table2.md     the table, the per-task counts and every incident
  OUT/filmstrips/<row>_<task>_<index>.jpg   the filmed trials (`film_trials`)
  OUT/trials.jsonl  the settings, then one record per played trial and row (with the monitor
                    rows' p_fail, p_comp, predicted phase, frame change as the alarm got it, the
                    command behind the frame and the simulator's success flag per control
                    step), appended as each ends: a
                    run that is cut
                    resumes there with the same command (the trials played before are not
                    played again; other settings are refused); `read_journal` reads it
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from rmjax import paths
from rmjax.data import schema
from rmjax.evaluation import calibration
from rmjax.orchestrator import filmstrip, scoring
from rmjax.orchestrator import graph as graph_lib
from data_pipelines.metaworld import closed_loop, skills
from data_pipelines.metaworld.tasks import get_task

ROWS = ("open_loop", "rmjax", "oracle")   # Table II
KNOWN_ROWS = ROWS + ("shadow",)           # and the calibration row (module docstring)
MONITOR_ROWS = ("rmjax", "shadow")        # rows that watch the bundle
TRIALS_FILE = "trials.jsonl"
# Per-step fields of a trial's record kept in trials.jsonl only (table2.json holds the summaries).
JOURNAL_ONLY = ("latencies_ms", "p_fail", "p_comp", "phase", "frame_change", "commanded", "completed", "incidents")


def film_trials(setups: Sequence[closed_loop.TrialSetup], per_task: int) -> set[str]:
    """Ids of the first ``per_task`` faulted trials of each task (filmed in every row)."""
    chosen, counts = set(), {}
    for setup in setups:
        if setup.failure_type != "none" and counts.get(setup.task, 0) < per_task:
            chosen.add(setup.trial_id)
            counts[setup.task] = counts.get(setup.task, 0) + 1
    return chosen


def _record(trial: closed_loop.Trial, score: scoring.TrialScore) -> dict:
    """What Table II keeps of a played trial (JSON): its summary, the monitor's latencies and
    its incidents (missed failures, false triggers)."""
    incidents = [{"trial": trial.setup.trial_id, "failure_type": trial.setup.failure_type, "kind": "missed",
                  "step": event.start, "sim_phase": schema.PHASES[int(trial.sim_phase[event.start])]}
                 for event in score.events if event.detected_at is None]
    raised = {event.step: event.raised_by for event in trial.events if event.kind == "alarm" and event.raised_by}
    incidents += [{"trial": trial.setup.trial_id, "failure_type": trial.setup.failure_type,
                   "kind": "false_trigger", "step": step, "sim_phase": schema.PHASES[int(trial.sim_phase[step])],
                   "after_success": any(trial.completed[:step + 1]),
                   **({"raised_by": raised[step]} if step in raised else {})} for step in score.false_alarms]
    return {"trial": trial.setup.trial_id, "task": trial.setup.task, "row": trial.row, "seed": trial.setup.seed,
            "failure_type": trial.setup.failure_type, "fault_onset": trial.fault_onset, "steps": trial.steps,
            "outcome": trial.outcome, "success": trial.success, "declared_complete": trial.declared_complete,
            "events": [dataclasses.asdict(event) for event in score.events],
            "false_alarms": list(score.false_alarms),
            "orchestrator": [[event.step, event.kind, event.detail] for event in trial.events
                             if event.kind != "edge"],
            "seconds": round(trial.seconds, 2),
            "latencies_ms": [p.latency_ms for p in trial.predictions if p is not None],
            "p_fail": [round(p.p_fail, 5) for p in trial.predictions] if trial.row in MONITOR_ROWS else [],
            "p_comp": [round(p.p_comp, 5) for p in trial.predictions] if trial.row in MONITOR_ROWS else [],
            **({"phase": [p.phase for p in trial.predictions],
                "frame_change": [None if change is None else round(change, 5) for change in trial.frame_changes_seen],
                "commanded": [None if command is None else round(command, 5) for command in trial.commanded],
                "completed": [int(value) for value in trial.completed]}
               if trial.row in MONITOR_ROWS else {}),
            "incidents": incidents}


def record_score(record: Mapping) -> scoring.TrialScore:
    """The score of a trials.jsonl record. A record written before ``declared_complete`` was
    kept (2026-12-24) tells it by its last orchestrator event: the completion rule's "done" is
    the one whose detail gives the p_comp that ended the trial."""
    declared = record.get("declared_complete")
    if declared is None:
        events = record.get("orchestrator") or []
        declared = bool(events) and events[-1][1] == "done" and events[-1][2].startswith("p_comp ")
    return scoring.TrialScore(tuple(scoring.FailureEvent(**event) for event in record["events"]),
                              tuple(record["false_alarms"]), record["success"], bool(declared))


def _journal(path, settings: Mapping | None = None) -> tuple[dict, dict[tuple[str, str, int], dict]]:
    """(the settings of OUT/trials.jsonl's header, (row, trial id, seed) -> record); ({}, {})
    when there is none. With ``settings``, a file written with other settings is refused. A
    last line cut by a kill is dropped (played again)."""
    if not path.exists():
        return {}, {}
    lines = path.read_text().splitlines()
    try:
        header = json.loads(lines[0]) if lines else {}
    except json.JSONDecodeError:
        header = {}
    before = header.get("settings", {})
    if settings is not None and before != (current := json.loads(json.dumps(settings))):
        differ = sorted(key for key in set(current) | set(before) if before.get(key) != current.get(key))
        raise ValueError(f"{path} holds trials played with other settings ({', '.join(differ) or 'no header'}): "
                         "resume with the same flags, or pass another --out")
    played = {}
    for number, line in enumerate(lines[1:], start=2):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if number == len(lines):
                break
            raise ValueError(f"{path}: line {number} is not JSON") from None
        played[record["row"], record["trial"], record["seed"]] = record
    return before, played


def read_journal(path, settings: Mapping) -> dict[tuple[str, str, int], dict]:
    """(row, trial id, seed) -> record of OUT/trials.jsonl (empty when there is none); refuses a
    file written with other settings. A last line cut by a kill is dropped (played again)."""
    return _journal(path, settings)[1]


def acting_records(path) -> tuple[list[dict], dict]:
    """The rmjax-row records of another run's trials.jsonl (its alarms acted on: recoveries ran)
    for calibrating on (``shadow_operating_point``), each with ``still_gate``: the motion gate its
    alarm ran with (the run's settings, per task where the run had a point per task), as the
    frame changes it recorded are gated by it; and the run's settings. A ValueError names a file
    without such records (or records without phases and frame changes)."""
    if not path.exists():
        raise ValueError(f"{path}: no trials journal")
    settings, played = _journal(path)
    alarm = settings.get("operating_point") or {}
    records = [record for record in played.values() if record["row"] == "rmjax"]
    if not records or not all("phase" in record and "frame_change" in record for record in records):
        raise ValueError(f"{path}: holds no rmjax-row trials with the monitor's phases and frame changes")
    for record in records:
        rule = alarm.get(record["task"], alarm) if "threshold" not in alarm else alarm
        record["still_gate"] = calibration.motion_gate(rule or {})
    return records, settings


def _progress(trial: closed_loop.Trial, score: scoring.TrialScore, done: int, total: int) -> str:
    latencies = [p.latency_ms for p in trial.predictions if p is not None and p.latency_ms > 0]
    latency = f" monitor p50 {np.median(latencies):.1f} ms" if latencies else ""
    events = ", ".join(f"{e.start}-{e.end}{' detected@%d' % e.detected_at if e.detected_at is not None else ' MISSED'}"
                       f"{' recovered' if e.recovered else ''}" for e in score.events) or "none"
    return (f"[{trial.row} {done}/{total}] {trial.setup.trial_id} {trial.setup.failure_type} "
            f"(onset {trial.fault_onset}): {trial.steps} steps, {trial.outcome}, "
            f"{'COMPLETED' if trial.success else 'not completed'}; failure events: {events}; "
            f"false triggers {list(score.false_alarms)};{latency} ({trial.seconds:.1f} s)")


def _film(trial: closed_loop.Trial, path: str) -> None:
    marked = [event.step for event in trial.events] + ([trial.fault_onset] if trial.fault_onset is not None else [])
    by_step: dict[int, list[tuple[str, str]]] = {}
    for event in trial.events:
        by_step.setdefault(event.step, []).append((event.kind, event.detail))
    if trial.fault_onset is not None:
        by_step.setdefault(trial.fault_onset, []).insert(0, ("fault", f"{trial.setup.failure_type} starts"))
    tiles = []
    for step in filmstrip.pick_steps(trial.steps, marked):
        prediction = trial.predictions[step]
        shown = None if prediction is None else {"phase": prediction.phase, "p_fail": prediction.p_fail,
                                                 "p_comp": prediction.p_comp}
        tiles.append(filmstrip.annotate(trial.film[step], step, trial.skills[step], shown, by_step.get(step, [])))
    title = (f"{trial.row}: {trial.setup.trial_id} {trial.setup.failure_type}, "
             f"{'completed' if trial.success else 'not completed'} ({trial.outcome})")
    filmstrip.write_image(path, filmstrip.filmstrip(tiles, title=title))


def run_table(setups: Sequence[closed_loop.TrialSetup], rows: Sequence[str],
              make_world: Callable[[str, bool], closed_loop.World], *, monitor=None,
              make_alarm: Callable[[str, str], object], out_dir: str, films: set[str] = frozenset(),
              settings: Mapping, truth_stride: int = 3, completion: tuple[float, int] | None = None,
              fresh_window_on_resume: bool = False, still_min_command: Mapping[str, float] | None = None,
              completion_alarm: bool = False, rearm_when_cleared: bool = False, rearm_hold_steps: int = 0,
              log=print) -> dict:
    """Plays ``setups`` in every row, writes OUT (module docstring; after each trial) and returns
    table2.json's dict.

    Args:
      make_world: (task, with_monitor_cameras) -> a `closed_loop.World` (cached by the caller).
      monitor: the rmjax row's client (`rmjax.orchestrator.monitors`); required for that row.
      make_alarm: ``(task name, row) ->`` a fresh alarm rule per trial (the run's operating point).
      films: trial ids to film (`film_trials`).
      settings: recorded in table2.json; must hold ``control_period_ms``.
      completion, fresh_window_on_resume: how the monitor rows run (``closed_loop.run_trial``).
      still_min_command: task -> the orchestrator's motion gate in the monitor rows (its operating
        point's ``stillness.min_command``; a task not in it, or None: gate 0, the frames behind
        no command at all).
      completion_alarm: the rmjax row's graphs raise an alarm when their chain is through and the
        monitor does not confirm completion (``graph.TaskGraph.alarm_unconfirmed_completion``);
        never in the shadow row, whose alarms are not acted on.
      rearm_when_cleared, rearm_hold_steps: the monitor rows' alarms re-arm after a recovery only
        once they have cleared, and not within ``rearm_hold_steps`` steps of the resume
        (``closed_loop.run_trial``).
    """
    unknown = [row for row in rows if row not in KNOWN_ROWS]
    if unknown or (set(rows) & set(MONITOR_ROWS) and monitor is None):
        raise ValueError(f"rows {list(rows)}: known rows {KNOWN_ROWS}; rows {list(MONITOR_ROWS)} need a monitor")
    out_dir = paths.as_path(out_dir, "--out")
    (out_dir / "filmstrips").mkdir(parents=True, exist_ok=True)
    journal = out_dir / TRIALS_FILE
    played = read_journal(journal, settings)
    if not played:
        journal.write_text(json.dumps({"settings": settings}) + "\n")
    records: dict[str, list[dict]] = {row: [] for row in rows}
    total = len(setups) * len(rows)
    done = 0
    tasks = list(dict.fromkeys(setup.task for setup in setups))
    # Trial by trial, every row, tasks in turn: a cut run holds the same trials in every row.
    for setup in sorted(setups, key=lambda setup: (setup.index, tasks.index(setup.task))):
        for row in rows:
            done += 1
            record = played.get((row, setup.trial_id, setup.seed))
            if record is not None:
                records[row].append(record)
                log(f"[{row} {done}/{total}] {setup.trial_id}: played before ({record['outcome']})")
                continue
            world = make_world(setup.task, row in MONITOR_ROWS)
            alarm = None if row == "open_loop" else graph_lib.ShadowAlarm() if row == "shadow" \
                else make_alarm(setup.task, row)
            trial = closed_loop.run_trial(world, setup, row, monitor if row in MONITOR_ROWS else None, alarm,
                                          film=setup.trial_id in films, truth_stride=truth_stride,
                                          completion=completion, fresh_window_on_resume=fresh_window_on_resume,
                                          still_min_command=(still_min_command or {}).get(setup.task, 0.0),
                                          completion_alarm=completion_alarm and row == "rmjax",
                                          rearm_when_cleared=rearm_when_cleared,
                                          rearm_hold_steps=rearm_hold_steps)
            score = scoring.score_trial(trial.truth, trial.alarms, trial.success,
                                        declared_complete=trial.declared_complete)
            records[row].append(_record(trial, score))
            with journal.open("a") as f:
                f.write(json.dumps(records[row][-1]) + "\n")
            log(_progress(trial, score, done, total))
            if trial.film:
                _film(trial, out_dir / "filmstrips" / f"{row}_{setup.task}_{setup.index:02d}.jpg")
        table = _table(records, settings, planned=len(setups))   # after every trial: a cut run keeps its table
        (out_dir / "table2.json").write_text(json.dumps(table, indent=1))
        (out_dir / "table2.md").write_text(_markdown(table))
    return table


def _table(records: Mapping[str, Sequence[Mapping]], settings: Mapping, planned: int) -> dict:
    rows, per_task, incidents, trials = {}, {}, {}, []
    for row, played in records.items():
        scores = [record_score(record) for record in played]
        rows[row] = scoring.table_row(scores)
        if row in MONITOR_ROWS:
            latencies = [latency for record in played for latency in record["latencies_ms"]]
            rows[row].update(scoring.latency_summary(latencies, settings["control_period_ms"]))
        for task in dict.fromkeys(record["task"] for record in played):
            per_task.setdefault(task, {})[row] = scoring.table_row(
                [score for record, score in zip(played, scores) if record["task"] == task])
        incidents[row] = [incident for record in played for incident in record["incidents"]]
        trials += [{key: value for key, value in record.items() if key not in JOURNAL_ONLY}
                   for record in played]
    return {"rows": rows, "per_task": per_task, "incidents": incidents, "trials": trials, "planned_trials": planned,
            "settings": dict(settings)}


def _markdown(table: Mapping) -> str:
    ordered = lambda rows: {name: rows[name] for name in KNOWN_ROWS if name in rows}  # noqa: E731
    played = min(row["trials"] for row in table["rows"].values())
    partial = ([f"**Partial run: {played} of the {table['planned_trials']} planned trials played so far** "
                "(the same trials in every row).", ""] if played < table["planned_trials"] else [])
    lines = ["# Table II: closed-loop Meta-World trials", "", *partial, scoring.table_markdown(ordered(table["rows"])),
             "Counts over all trials (every row plays the same seeds); definitions in "
             "`rmjax/orchestrator/scoring.py`.", "", "## Per task", ""]
    for task, rows in table["per_task"].items():
        lines += [f"### {task}", "", scoring.table_markdown(ordered(rows))]
    lines += ["## Missed failures and false recovery triggers (control steps)", ""]
    for row, listed in table["incidents"].items():
        text = "; ".join(f"{i['trial']} ({i['failure_type']}) {i['kind']} at step {i['step']} "
                         f"(simulator phase {i['sim_phase']}" + (", the task already done" if i.get("after_success") else "")
                         + (f", by {i['raised_by']}" if "raised_by" in i else "") + ")" for i in listed) or "none"
        lines.append(f"- {scoring.ROW_TITLES.get(row, row)}: {text}")
        flagged = [i for i in listed if i["kind"] == "false_trigger" and "after_success" in i]
        if flagged:
            lines.append(f"  - false recovery triggers after the simulator had reported the task done: "
                         f"{sum(i['after_success'] for i in flagged)} of {len(flagged)}")
    lines += ["", "## Settings", "", "```", json.dumps(table["settings"], indent=1), "```", ""]
    return "\n".join(lines)


SHADOW_TRIALS = "closed-loop shadow trials"     # operating_point.json's chosen_on
# min_command candidates of the orchestrator's motion gate (|xyz| of a command in [-1, 1]^3;
# graph.motion_gate), tried by the shadow calibration with every other option; 0: only the
# frames behind no command at all.
COMMAND_GRID = calibration.DEFAULT_COMMAND_GRID
SHADOW_SETTINGS = ("bundle", "tasks", "trials_per_task", "seed", "cameras", "image_size", "action_repeat")


def shadow_calibration_episodes(records: Sequence[Mapping], min_command: float = 0.0) -> list:
    """Shadow-row records (trials.jsonl) -> their nominal and failure episodes
    (``scoring.shadow_episodes``), in trial order, with their predicted phases, frame changes
    and instruction where the records hold them (records of before those fields: p_fail only).
    The frame changes as the orchestrator's motion gate ``min_command`` would have passed them to
    the alarm (``graph.motion_gate``; the recorded ones already withhold the steps of a finished
    skill), from the records' commands (at 0 the frames behind no command at all; above 0 the
    commands are required); a record of a run with a stricter gate (``still_gate``,
    ``acting_records``) is refused."""
    if not records:
        raise ValueError("no shadow trials played")
    episodes = []
    for record in records:
        extra = {}
        if "phase" in record and "frame_change" in record:
            change = record["frame_change"]
            if record.get("still_gate", 0.0) > min_command:
                raise ValueError(f"trial {record['trial']} ran with motion gate {record['still_gate']}: its frame "
                                 f"changes cannot be scored under the weaker gate {min_command}")
            if min_command > 0 or "commanded" in record:   # at 0 the frames behind no command at all
                if len(record.get("commanded", ())) != len(change):
                    raise ValueError(f"shadow trial {record['trial']} has no command per step (of its {len(change)}): "
                                     f"no motion gate (min_command {min_command}) can be applied")
                change = [graph_lib.motion_gate(value, False, command, min_command)
                          for value, command in zip(change, record["commanded"])]
            extra = {"pred_phase": [schema.PHASE_TO_INDEX[name] for name in record["phase"]],
                     "frame_change": change, "instruction": get_task(record["task"]).instruction}
        episodes += scoring.shadow_episodes(record["p_fail"], record_score(record), record["trial"], **extra)
    return episodes


def shadow_completion_rule(records: Sequence[Mapping], target_premature_per_episode: float,
                           settings: Mapping) -> dict:
    """The completion rule chosen on shadow trials in which the monitor never declared the task
    done (``launch.closed_loop --calibrate --completion_rule=never``: each trial runs its chain to
    the last node's time-out, so its p_comp is seen over the whole trial). Each trial is one
    episode of ``calibration.calibrate_completion`` whose completed steps are the simulator's
    success flag (``completed``): a failed trial never completes, so a declaration in it is
    premature, the loop's false completion. ``closed_loop`` records which trials."""
    missing = [record["trial"] for record in records if not record.get("completed") or not record.get("p_comp")]
    if not records or missing:
        raise ValueError("shadow_completion_rule: needs shadow trials with the monitor's p_comp and the simulator's "
                         f"success per step ({'none given' if not records else 'missing in ' + ', '.join(missing[:5])})")
    episodes = []
    for record in records:
        steps = len(record["p_comp"])
        zeros = np.zeros(steps, np.int32)
        episodes.append({"true_phase": zeros, "pred_phase": zeros, "p_fail": np.zeros(steps), "true_fail": zeros,
                         "p_comp": np.asarray(record["p_comp"]), "true_comp": np.asarray(record["completed"]),
                         "label_mask": np.ones(steps, bool), "is_nominal": record["failure_type"] == "none",
                         "episode_id": record["trial"]})
    rule = calibration.calibrate_completion(episodes, target_premature_per_episode=target_premature_per_episode,
                                            chosen_on=SHADOW_TRIALS)
    rule["closed_loop"] = {"trials": len(records), **{key: settings.get(key) for key in SHADOW_SETTINGS}}
    return rule


def graph_phase_ranks(tasks: Sequence[str]) -> dict[str, dict[str, float]]:
    """instruction -> {phase: rank}: each task graph's nominal phase order (node i of m ranks
    i / m), the phase-progress alarm's order for trials of the loop (no phase labels there)."""
    ranks = {}
    for task in tasks:
        phases = skills.GRAPHS[get_task(task).name].phases
        ranks[get_task(task).instruction] = {phase: index / len(phases) for index, phase in enumerate(phases)}
    return ranks


def shadow_operating_point(records: Sequence[Mapping], target_false_alarms_per_episode: float,
                           settings: Mapping, command_grid: Sequence[float] = COMMAND_GRID) -> dict:
    """The operating point chosen on shadow-row records as on a validation split
    (``calibration.calibrate`` over ``shadow_calibration_episodes``; with the records' phases the
    phase-progress alarm over ``graph_phase_ranks`` and the stillness alarm are candidates too,
    the latter under each motion gate of ``command_grid`` where the records hold their commands:
    the best point's gate is its ``stillness.min_command``, every gate's choice is listed in
    ``motion_gates``; records of acting runs, ``acting_records``, admit only gates at least as
    strict as theirs). ``closed_loop`` records which trials (``SHADOW_SETTINGS``)."""
    with_phases = all("phase" in record for record in records)
    ranks = graph_phase_ranks(sorted({record["task"] for record in records})) if with_phases else None

    def choose(min_command):
        return calibration.calibrate(shadow_calibration_episodes(records, min_command), chosen_on=SHADOW_TRIALS,
                                     target_false_alarms_per_episode=target_false_alarms_per_episode,
                                     phase_ranks=ranks)

    strictest = max((record.get("still_gate", 0.0) for record in records), default=0.0)
    if not (command_grid and records and all("commanded" in record for record in records)):
        point = choose(strictest)
    else:
        point = calibration.choose_motion_gate(choose, [g for g in command_grid if g >= strictest] + [strictest])
    point["closed_loop"] = {"trials": len(records), **{key: settings.get(key) for key in SHADOW_SETTINGS}}
    return point


def shadow_operating_points_per_task(records: Sequence[Mapping], target_false_alarms_per_episode: float,
                                     settings: Mapping, command_grid: Sequence[float] = COMMAND_GRID) -> dict:
    """One operating point per task (the monitor knows the instruction at deployment), each
    chosen by ``shadow_operating_point`` on that task's shadow records alone for the same budget
    per nominal piece::

      {"per_task": {task: point}, "chosen_on", "target_false_alarms_per_episode",
       "num_nominal_episodes", "num_failure_episodes", "validation": the detection of every task's
       point on its own pieces, pooled (``calibration.detection_of``), "closed_loop"}

    ``task_points`` reads it back (with a single point's file too)."""
    if not records:
        raise ValueError("no shadow trials played")
    per_task, episodes, alarms = {}, [], []
    for task in sorted({record["task"] for record in records}):
        mine = [record for record in records if record["task"] == task]
        point = per_task[task] = shadow_operating_point(mine, target_false_alarms_per_episode, settings, command_grid)
        pieces = shadow_calibration_episodes(mine, calibration.motion_gate(point))
        episodes += pieces
        alarms += [calibration.episode_alarms(piece, point) for piece in pieces]
    return {"per_task": per_task, "chosen_on": SHADOW_TRIALS,
            "target_false_alarms_per_episode": target_false_alarms_per_episode,
            "num_nominal_episodes": sum(e.is_nominal for e in episodes),
            "num_failure_episodes": sum(not e.is_nominal for e in episodes),
            "validation": calibration.detection_of(episodes, alarms),
            "closed_loop": {"trials": len(records), **{key: settings.get(key) for key in SHADOW_SETTINGS}}}


def task_points(point: Mapping, tasks: Sequence[str], where: str = "operating point") -> dict[str, Mapping]:
    """task -> its operating point: ``point["per_task"][task]`` for a file of
    ``shadow_operating_points_per_task`` (a ValueError naming ``where`` and the tasks it lacks),
    else ``point`` for every task. Each is checked (``calibration.check_operating_point``)."""
    if "per_task" not in point:
        calibration.check_operating_point(point, where)
        return {task: point for task in tasks}
    per_task = point["per_task"]
    missing = [task for task in tasks if task not in per_task]
    if missing:
        raise ValueError(f"{where}: per_task holds no operating point for {missing} (it has {sorted(per_task)})")
    for task in tasks:
        calibration.check_operating_point(per_task[task], f"{where}: per_task.{task}")
    return {task: per_task[task] for task in tasks}


def task_phases(tasks: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """task -> the phases its graph advances on (what a monitor's vocabulary must hold)."""
    return {task: skills.GRAPHS[get_task(task).name].phases for task in tasks}
