r"""Closed-loop Meta-World trials with the skill-graph orchestrator: Table II and filmstrips.

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl python -m launch.closed_loop \
        --bundle=BUNDLE --trials=40 --out=DIR [--http] [--tasks=pick-place,push] \
        [--cameras=corner4,behindGripper] [--image_size=128] [--operating_point=FILE] \
        [--rows=open_loop,rmjax,oracle] [--action_repeat=2] [--films=1] [--film_camera=CAM] [--seed=0] \
        [--completion_rule=calibrated|graph|never] [--completion_alarm] [--fresh_window_on_resume] [--rearm_when_cleared] \
        [--rearm_hold_steps=0]

    # An operating point calibrated on shadow trials of the loop itself (other seeds):
    python -m launch.closed_loop --bundle=BUNDLE --calibrate --seed=1 --trials=40 --out=CAL \
        [--target_false_alarms=0.1] [--per_task] [--acting_trials=DIR,...]
    python -m launch.closed_loop --bundle=BUNDLE --operating_point=CAL/operating_point.json --out=DIR

Rows on the same seeds: open loop (no monitor), rmjax (the bundle, in process or with
``--http`` through the HTTP service on a loopback port) and oracle (the simulator's phase,
success and failure truth as the monitor). Alarms follow the run's calibrated operating point:
``--operating_point`` (an ``operating_point.json``), else the bundle's own (chosen on the
offline validation split), and so does the monitor's completion: the operating point's
completion rule (p_comp >= threshold for ``steps`` steps in a row, chosen on the validation split
by ``launch.calibrate``) where it has one, else the task graph's; and so does the orchestrator's
motion gate of the stillness alarm (``stillness.min_command``, chosen by ``launch.calibrate`` on
the recorded commands or by ``--calibrate`` on shadow trials; at every gate the frames behind no
arm command at all are withheld, ``rmjax.orchestrator.graph``). ``--completion_alarm``: a chain that
is through while the monitor does not confirm completion raises an alarm (recovery) instead of
ending the trial; ``--rearm_when_cleared``: after a recovery the alarm fires again only once it has
cleared (not when it persists for the graph's ``rearm_steps``); ``--rearm_hold_steps=N``: and not
within N steps of the graph's resume (a refractory period after each recovery). The bundle is
refused before the first trial when its cameras, frame size or phase vocabulary do not match
the simulator and the task graphs. The simulator renders the bundle's cameras at the bundle's
frame size unless ``--cameras`` / ``--image_size`` say otherwise (then a mismatch is refused);
without a bundle it renders corner4,behindGripper at 64 px. Writes DIR/table2.json,
DIR/table2.md and DIR/filmstrips/ (``data_pipelines/metaworld/table2.py``); one line per trial
on the console. Resumable: every played trial is appended to DIR/trials.jsonl, and the same
command after a kill plays only the trials not yet there (other flags on that DIR are refused).

``--calibrate`` plays the shadow row instead (the bundle drives the graph, its alarms are
never acted on: no recovery) on ``--seed``'s trials, cuts every trial into nominal and failure
episodes at its ground-truth failure events (``rmjax.orchestrator.scoring.shadow_episodes``)
and chooses the alarm on them as ``launch.calibrate`` does on the validation split (the
split-conformal threshold per (k, n) for ``--target_false_alarms`` per nominal episode, then the
best detection; with the phase-progress alarm over the task graphs' phase order and the stillness
alarm over the monitor's frame changes, under each motion gate of ``table2.COMMAND_GRID``, as
candidates): DIR/operating_point.json, which records the seed, and DIR/detection_curve.png
(recall vs false alarms per nominal episode on those trials). ``--per_task`` chooses one point
per task instead, each on that task's shadow trials for the same budget (the monitor is given
the instruction, so the orchestrator knows the task): ``{"per_task": {task: point}, ...}`` with
the pooled detection in ``validation`` (``table2.shadow_operating_points_per_task``), one
DIR/detection_curve_<task>.png each; a run with such a file gives each task's trials its own
alarm and motion gate (a file without one of the run's tasks is refused). Shadow trials never
show a recovery; ``--acting_trials=DIR,...`` adds the rmjax-row trials of other runs of the
bundle on other seeds, whose alarms acted (``table2.acting_records``), to the trials chosen on
(their frame changes were gated by their own alarm, so only motion gates at least as strict
are tried; a run on any of those seeds is refused like one on ``--seed``). The budget is not a setting of
the trials: the same command with another ``--target_false_alarms`` re-chooses the point from
the trials already played (and overwrites both files). A run with that operating
point on the same ``--seed`` is refused (it would be tested on the trials it was chosen on).
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("MUJOCO_GL", "egl")

from absl import app, flags  # noqa: E402

from data_pipelines.metaworld import closed_loop, render, table2  # noqa: E402
from data_pipelines.metaworld.tasks import get_task  # noqa: E402
from rmjax import paths  # noqa: E402
from rmjax.evaluation import calibration, plots  # noqa: E402
from rmjax.orchestrator import monitors  # noqa: E402
from rmjax.serve.bundle import load_bundle  # noqa: E402
from rmjax.serve.http import make_server  # noqa: E402
from rmjax.serve.streaming import StreamingMonitor  # noqa: E402

FLAGS = flags.FLAGS
OPERATING_POINT_FILE = "operating_point.json"
DETECTION_CURVE_FILE = "detection_curve.png"     # --calibrate: recall vs false alarms on the shadow trials
DEFAULT_CAMERAS = ("corner4", "behindGripper")
DEFAULT_IMAGE_SIZE = 64


def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("bundle", None, "Serving bundle (python -m launch.export); needed for the rmjax row.")
    flags.DEFINE_integer("trials", 40, "Trials per task (each row plays the same ones).")
    flags.DEFINE_string("out", None, "Output directory.")
    flags.DEFINE_bool("http", False, "Reach the bundle through the HTTP service (a loopback port) instead of "
                      "in process.")
    flags.DEFINE_list("tasks", ["pick-place", "peg-insert-side", "push", "button-press-topdown"], "Monitor tasks.")
    flags.DEFINE_list("rows", ["open_loop", "rmjax", "oracle"], "Rows of the table.")
    flags.DEFINE_list("cameras", None, "Simulator cameras shown to the monitor (default: the bundle's, else "
                      f"{','.join(DEFAULT_CAMERAS)}).")
    flags.DEFINE_integer("image_size", None, "Simulator frame size (pixels, square; default: the bundle's, else "
                         f"{DEFAULT_IMAGE_SIZE}).")
    flags.DEFINE_string("operating_point", None, "operating_point.json of the run (default: the bundle's).")
    flags.DEFINE_integer("action_repeat", 2, "Simulator steps (12.5 ms) per control step and monitor call.")
    flags.DEFINE_integer("films", 1, "Filmstrips: the first N faulted trials of each task, in every row.")
    flags.DEFINE_string("film_camera", None, "Camera the filmstrips show (default: the first simulator camera; "
                        "any simulator camera, e.g. gripperPOV for the wrist's view).")
    flags.DEFINE_integer("truth_stride", 3, "Ground truth evaluated every N control steps (changes bisected).")
    flags.DEFINE_integer("seed", 0, "Base seed of the trials.")
    flags.DEFINE_enum("completion_rule", "calibrated", ["calibrated", "graph", "never"],
                      "When the monitor declares the task done: the run's completion rule (chosen on validation, "
                      "in the operating point; the graph's own where it has none), the graph's own "
                      "(p_comp >= 0.5 twice), or never (each trial runs its chain to the last time-out; with "
                      "--calibrate the completion rule is then chosen on the shadow trials too).")
    flags.DEFINE_bool("completion_alarm", False, "rmjax row: when the skill chain is through and the monitor does not "
                      "confirm completion within the skill time-out, raise an alarm (recovery) instead of ending the "
                      "trial (graph.TaskGraph.alarm_unconfirmed_completion).")
    flags.DEFINE_bool("rearm_when_cleared", False, "After a recovery the alarm re-arms only once it has cleared (by "
                      "default also when it persists for the graph's rearm_steps, 8: the recovery did not remove the "
                      "failure, try again).")
    flags.DEFINE_integer("rearm_hold_steps", 0, "After a recovery the alarm stays disarmed for this many steps of the "
                         "resumed graph (a refractory period: a re-grasp or a second press looks like the failure "
                         "it recovers from until it is under way).", lower_bound=0)
    flags.DEFINE_bool("fresh_window_on_resume", False, "When the graph resumes after a recovery, the monitor starts a "
                      "new window (it does not see the recovery's frames).")
    flags.DEFINE_bool("calibrate", False, "Play the shadow row (alarms not acted on) and choose the operating point on "
                      "its trials: OUT/operating_point.json (then test it on another --seed).")
    flags.DEFINE_list("acting_trials", [], "--calibrate: OUT dirs of other runs (other seeds) whose rmjax-row trials, "
                      "alarms acted on, are chosen on with the shadow trials (they show recoveries).")
    flags.DEFINE_bool("per_task", False, "--calibrate: one operating point per task, each chosen on that task's "
                      "shadow trials for the budget (the monitor knows the instruction).")
    flags.DEFINE_float("target_false_alarms", calibration.DEFAULT_TARGET_FALSE_ALARMS,
                       "--calibrate: false-alarm budget per nominal episode (alpha of the conformal bound).")
    flags.DEFINE_float("target_premature", calibration.DEFAULT_TARGET_PREMATURE,
                       "--calibrate --completion_rule=never: premature-completion budget per trial of the "
                       "completion rule chosen on the shadow trials.")


def _bundle_point(bundle: str | None) -> dict:
    """The bundle's operating_point.json ({} without a bundle, or for a bundle without one)."""
    file = paths.as_path(bundle, "--bundle") / OPERATING_POINT_FILE if bundle else None
    return json.loads(file.read_text()) if file is not None and file.is_file() else {}


def _operating_point(path: str | None, bundle_point: dict, bundle: str | None) -> dict:
    """``--operating_point``'s file, else the bundle's point (``_bundle_point``)."""
    if path:
        file = paths.as_path(path, "--operating_point")
        if not file.is_file():
            raise app.UsageError(f"no operating point at --operating_point={file}")
        return json.loads(file.read_text())
    if not bundle_point:
        raise app.UsageError(f"no operating point: bundle {bundle} has no {OPERATING_POINT_FILE}; pass "
                             "--operating_point=operating_point.json")
    return bundle_point


NEVER_COMPLETE = (math.inf, 1)   # --completion_rule=never: p_comp never reaches it


def completion_rule(points: list[dict]) -> tuple[float, int] | None:
    """(p_comp threshold, steps in a row) of the first of ``points`` (operating points) with a
    calibrated completion rule (``calibration.calibrate_completion``); None: the graphs' own."""
    for point in points:
        if point.get("completion"):
            return float(point["completion"]["threshold"]), int(point["completion"]["steps"])
    return None


def alarm_settings(point: dict, by_task: dict) -> dict:
    """What table2.json records of the alarm: its p_fail rule, regress_steps and stillness;
    per task for a file of one point per task (``table2.task_points``)."""
    def one(task_point):
        rule = calibration.as_rule(task_point)
        return {"threshold": rule.threshold, "k": rule.k, "n": rule.n,
                "regress_steps": (calibration.progress_rule(task_point) or {}).get("regress_steps"),
                "stillness": calibration.stillness_rule(task_point)}

    return {task: one(task_point) for task, task_point in by_task.items()} if "per_task" in point else one(point)


def write_detection_curve(records: list[dict], point: dict, path) -> None:
    """The recall vs false-alarms PNG of ``point`` on its shadow ``records`` (``path``)."""
    episodes = table2.shadow_calibration_episodes(records, calibration.motion_gate(point))
    curve = calibration.detection_curve(episodes, point["k"], point["n"],
                                        forced=calibration.forced_alarms(episodes, point))
    plots.plot_detection_curve(curve, point["validation"], point, str(path))


def check_not_calibrated_on(point: dict, seed: int, source: str) -> None:
    """Refuses an operating point that ``--calibrate`` chose on the trials of ``seed`` (shadow
    or, with ``--acting_trials``, acting)."""
    trials = point.get("closed_loop") or {}
    seeds = {trials.get("seed"), *(run["seed"] for run in trials.get("acting_trials", ()))}
    if point.get("chosen_on") == table2.SHADOW_TRIALS and seed in seeds:
        raise app.UsageError(f"{source} was calibrated on the shadow trials of --seed={seed}: test it on another "
                             "--seed")


def simulator_view(cameras: list[str] | None, image_size: int | None,
                   spec: monitors.MonitorSpec | None) -> tuple[tuple[str, ...], int]:
    """The cameras and square frame size the simulator renders: the flags where given, else the
    monitor's (``spec``; ``None`` without a bundle), else the defaults. A non-square monitor
    frame needs ``--image_size`` (and is then refused by ``check_compatible``)."""
    if cameras is None:
        cameras = spec.cameras if spec is not None else DEFAULT_CAMERAS
    if image_size is None:
        if spec is None:
            image_size = DEFAULT_IMAGE_SIZE
        elif spec.image_hw[0] == spec.image_hw[1]:
            image_size = spec.image_hw[0]
        else:
            raise app.UsageError(f"the bundle's frames are {list(spec.image_hw)} (not square): "
                                 "the simulator renders square frames, pass --image_size")
    return tuple(cameras), int(image_size)


def film_view(film_camera: str | None, cameras: tuple[str, ...]) -> str:
    """The camera the filmstrips show: ``--film_camera`` where given (any simulator camera, shown
    to the monitor or not), else the first of ``cameras``."""
    film_camera = film_camera or cameras[0]
    if film_camera not in render.KNOWN_CAMERAS:
        raise app.UsageError(f"--film_camera={film_camera}: not a simulator camera ({', '.join(render.KNOWN_CAMERAS)})")
    return film_camera


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if not FLAGS.out:
        raise app.UsageError("--out is required")
    paths.exit_unless_writable(FLAGS.out, "--out")
    rows = ("shadow",) if FLAGS.calibrate else tuple(FLAGS.rows)
    if set(rows) & set(table2.MONITOR_ROWS) and not FLAGS.bundle:
        raise app.UsageError(f"rows {list(rows)} need --bundle (or leave them out of --rows)")
    logging.getLogger().setLevel(logging.WARNING)
    tasks = tuple(get_task(name).name for name in FLAGS.tasks)
    by_task = {}    # task -> the alarm's operating point: none for the shadow row
    bundle_point = _bundle_point(FLAGS.bundle)
    points = [bundle_point]
    if not FLAGS.calibrate:
        point = _operating_point(FLAGS.operating_point, bundle_point, FLAGS.bundle) \
            if (FLAGS.bundle or FLAGS.operating_point) else {"threshold": 0.5, "k": 1, "n": 1}
        source = FLAGS.operating_point or "the bundle's operating point"
        check_not_calibrated_on(point, FLAGS.seed, source)
        by_task = table2.task_points(point, tasks, source)
        points.insert(0, point)
    completion = (completion_rule(points) if FLAGS.completion_rule == "calibrated"
                  else NEVER_COMPLETE if FLAGS.completion_rule == "never" else None)
    monitor, server = None, None
    if set(rows) & set(table2.MONITOR_ROWS):
        bundle = load_bundle(FLAGS.bundle)
        if FLAGS.http:
            server = make_server(bundle, "127.0.0.1", 0)
            threading.Thread(target=server.serve_forever, daemon=True).start()
            monitor = monitors.HTTPMonitor(server.url)
        else:
            monitor = monitors.InProcessMonitor(StreamingMonitor(bundle))
    cameras, size = simulator_view(FLAGS.cameras, FLAGS.image_size, monitor.spec if monitor else None)
    if monitor is not None:
        # Refused here, before any simulator is built, when the bundle does not fit.
        monitors.check_compatible(monitor.spec, cameras, (size, size), table2.task_phases(tasks),
                                  source=f"bundle {FLAGS.bundle}")
    render.check_cameras(cameras)
    film_camera = film_view(FLAGS.film_camera, cameras)
    worlds = {}

    def make_world(task, with_cameras):
        key = (task, with_cameras)
        if key not in worlds:
            worlds[key] = closed_loop.World(get_task(task), cameras if with_cameras else (), size,
                                            FLAGS.action_repeat, film_camera=film_camera)
        return worlds[key]

    setups = closed_loop.plan_trials(tasks, FLAGS.trials, FLAGS.seed)
    period = 1000.0 * closed_loop.SIM_DT * FLAGS.action_repeat
    settings = {"bundle": FLAGS.bundle, "transport": "http" if FLAGS.http else "in_process", "tasks": list(tasks),
                "trials_per_task": FLAGS.trials, "seed": FLAGS.seed, "cameras": list(cameras), "image_size": size,
                "action_repeat": FLAGS.action_repeat, "control_period_ms": period, "truth_stride": FLAGS.truth_stride,
                "operating_point": alarm_settings(point, by_task) if by_task else None,
                "completion": ("never" if FLAGS.completion_rule == "never" else None if completion is None
                               else {"threshold": completion[0], "steps": completion[1]}),
                "fresh_window_on_resume": FLAGS.fresh_window_on_resume,
                **({"completion_alarm": True} if FLAGS.completion_alarm else {}),
                **({"rearm_when_cleared": True} if FLAGS.rearm_when_cleared else {}),
                **({"rearm_hold_steps": FLAGS.rearm_hold_steps} if FLAGS.rearm_hold_steps else {})}
    try:
        table = table2.run_table(setups, rows, make_world, monitor=monitor,
                                 make_alarm=lambda task, row: calibration.AlarmState(
                                     by_task[task] if row == "rmjax" else calibration.as_rule(by_task[task]),
                                     instruction=get_task(task).instruction),
                                 out_dir=FLAGS.out, films=table2.film_trials(setups, FLAGS.films),
                                 settings=settings, truth_stride=FLAGS.truth_stride, completion=completion,
                                 fresh_window_on_resume=FLAGS.fresh_window_on_resume,
                                 still_min_command={task: calibration.motion_gate(p) for task, p in by_task.items()},
                                 completion_alarm=FLAGS.completion_alarm, rearm_when_cleared=FLAGS.rearm_when_cleared,
                                 rearm_hold_steps=FLAGS.rearm_hold_steps, log=lambda line: print(line, flush=True))
    finally:
        if monitor is not None:
            monitor.close()
        if server is not None:
            server.shutdown()
            server.server_close()
        for world in worlds.values():
            world.close()
    out = paths.as_path(FLAGS.out, "--out")
    print((out / "table2.md").read_text().split("## Per task")[0], flush=True)
    print(json.dumps(table["rows"], indent=1))
    if FLAGS.calibrate:
        shadow = [record for (row, _, _), record in table2.read_journal(out / table2.TRIALS_FILE, settings).items()
                  if row == "shadow"]
        acting = []
        for run in FLAGS.acting_trials:
            records, run_settings = table2.acting_records(paths.as_path(run, "--acting_trials") / table2.TRIALS_FILE)
            if run_settings.get("seed") == FLAGS.seed or run_settings.get("bundle") != FLAGS.bundle:
                raise app.UsageError(f"--acting_trials={run}: its trials must be of this bundle and another --seed "
                                     f"(it has seed {run_settings.get('seed')}, bundle {run_settings.get('bundle')})")
            acting.append({"out": run, "seed": run_settings["seed"], "trials": len(records)})
            shadow += records
        choose = table2.shadow_operating_points_per_task if FLAGS.per_task else table2.shadow_operating_point
        point = choose(shadow, FLAGS.target_false_alarms, settings)
        if acting:
            for block in [point] + list(point.get("per_task", {}).values()):
                block["closed_loop"]["acting_trials"] = acting
        if FLAGS.completion_rule == "never":
            point["completion"] = table2.shadow_completion_rule(shadow, FLAGS.target_premature, settings)
        elif bundle_point.get("completion"):
            point["completion"] = bundle_point["completion"]    # the rule the shadow trials ran with
        (out / OPERATING_POINT_FILE).write_text(json.dumps(point, indent=1))
        if FLAGS.per_task:
            for task, task_point in point["per_task"].items():
                print(f"{task}:\n" + calibration.summary(task_point))
                write_detection_curve([r for r in shadow if r["task"] == task], task_point,
                                      out / DETECTION_CURVE_FILE.replace(".png", f"_{task}.png"))
            print("pooled over the tasks: " + ", ".join(f"{key} {value}" for key, value in point["validation"].items()))
        else:
            print(calibration.summary(point))
            write_detection_curve(shadow, point, out / DETECTION_CURVE_FILE)
        print(f"operating point: {out / OPERATING_POINT_FILE} (test it on another --seed than {FLAGS.seed})")


if __name__ == "__main__":
    define_flags()
    app.run(main)
