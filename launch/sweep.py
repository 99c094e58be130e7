r"""Expands a big_vision style sweep file into stage-1, training, calibration and evaluation
runs, then Table I; runs them unattended and resumably on one machine, or prints them.

    python -m launch.sweep --sweep=configs/study.py --workdir=ROOT --var=data=/data/metaworld \
        [--run | --dry_run | --collect=docs/results/study]

A sweep file defines ``get_hyper(hyper)``, returning a list of points (dicts) built with the
``hyper`` helpers below (``product``, ``sweep``, ``fixed``, ``chainit``, ``zipit``, as in
big_vision's sweeps), ``run_labels(point) -> {"method", "budget", "seed"}``, ``MONITOR_CONFIG``
(the ``--config`` of ``launch.monitor``) and ``EVAL_DATA`` (the held-out RLDS directory); it
may define ``STAGE1_RUNS`` (``{name: {"config": PRETRAIN_CONFIG, "config.KEY": value, ...}}``,
the stage-1 runs the points start from), ``DEFAULT_VARS``, ``CALIBRATE`` (False: no
``launch.calibrate`` step) and ``CONFORMAL_DATA`` (the held-out nominal runs that set the
alarm's thresholds: ``launch.calibrate --conformal_data``; absent: the validation split). Keys
of a point that start with ``config.`` become ``--config.KEY=VALUE`` overrides; other keys are labels (e.g. ``method``). String values may
hold ``{name}`` placeholders filled from ``--var name=value``, ``{root}`` (ROOT), ``{workdir}``
(the run's directory) and ``{stage1_NAME}`` (``ROOT/stage1_NAME/export``, the export of the
stage-1 run NAME; using it makes the run depend on NAME).

Jobs, in order: each point's missing stage-1 dependencies (``launch.pretrain`` into
``ROOT/stage1_NAME``, once each), then the point itself, the run ``ROOT/<method>_b<budget>_s<seed>``:
``launch.monitor`` (train), ``launch.calibrate`` (``operating_point.json`` on the validation
split), ``launch.evaluate`` (into ``<run>/eval``); ``ROOT/table1.md`` (``launch.evaluate
--table`` over every evaluated run) is rewritten after each evaluation.

Without ``--run`` (or with ``--dry_run``) the commands are printed, one line per job, for a
cluster scheduler. With ``--run`` they run here one after another, one progress line per job
(the commands' own output goes to ``<job>/sweep.log``), and ``ROOT/commands.md`` records the
machine (``nproc``, CPU model, date, commit) and every command. Resumable at any point: a
finished step leaves ``<job>/.sweep/<step>.done`` (written only after the step exits with
0) and is skipped, if the run is still the one its command makes: ``launch.check_config``
(one process) first compares the config each finished run recorded with the one its command
resolves to now, and a job that differs (a default changed in the config file, another
``--var``) is reported STALE with the changed keys and counted as failed (its dependents are
skipped): neither kept silently nor trained over. The later steps only read the trained run,
so one whose command changed since it finished (its marker records the command; e.g.
``CONFORMAL_DATA`` added to the sweep file) runs again, and with it every step after it, the
progress line naming the arguments that changed. An interrupted step is redone, and the
launchers resume from their own checkpoints (under the recorded config only); the
evaluation writes into ``eval.partial`` and is renamed to ``eval`` when complete. SIGTERM / SIGINT are passed on to the running step (the launchers save a
checkpoint) and the sweep then exits; if the sweep itself is killed, its step receives
SIGTERM too (``PR_SET_PDEATHSIG``). One sweep at a time per ROOT (``ROOT/.sweep.lock``). A
failed step is reported and its dependents skipped; the others go on (exit status 1 at the end).
The steps share JAX's persistent compilation cache in ``ROOT/jax_cache`` (or
``$JAX_COMPILATION_CACHE_DIR``): runs of one method differ in budget and seed, not in the
programs they compile, so only a sweep's first run of each pays for compiling them (keyed by
program, flags and JAX version: a stale entry is never read).

``--only=PATTERN,...`` keeps the jobs whose names match (``fnmatch``) and the stage-1 jobs they
need, e.g. ``--only='random_*'`` (no stage-1 data needed). ``--collect=DEST`` copies the small files of every finished job (``report.json``,
``predictions.csv``, ``operating_point.json`` and the predictions it was chosen on, ``config.json``,
``metrics.jsonl``, the detection curve; stage-1: ``metrics.jsonl``) to ``DEST/<job>/``, merges ``commands.md`` into
``DEST``'s and rewrites ``DEST/table1.md`` over every run in ``DEST``: a study spread over
sessions on machines whose disks do not last collects into one Table I (a file that would
replace another run's, e.g. a stage-1 run redone in a later session, goes beside it, dated).
"""

from __future__ import annotations

import ctypes
import dataclasses
import datetime
import fcntl
import filecmp
import fnmatch
import importlib.util
import itertools
import json
import os
import platform
import re
import shlex
import shutil
import signal
import string
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from absl import app, flags, logging

from rmjax import logs, paths

EVAL_SUBDIR = "eval"
PARTIAL_SUFFIX = ".partial"
TABLE_FILE = "table1.md"  # = rmjax.evaluation.report.TABLE_FILE (not imported: keeps this CLI light)
COMMANDS_FILE = "commands.md"
LOCK_FILE = ".sweep.lock"
COMPILATION_CACHE_DIR = "jax_cache"  # JAX_COMPILATION_CACHE_DIR of the steps, under ROOT
MARKER_DIR = ".sweep"
LOG_FILE = "sweep.log"
STAGE1_PREFIX = "stage1_"
EXPORT_SUBDIR = "export"
# The launcher module of each step (a sweep file may replace them with ``LAUNCHERS``).
LAUNCHERS = {"pretrain": "launch.pretrain", "train": "launch.monitor", "calibrate": "launch.calibrate",
             "evaluate": "launch.evaluate", "check_config": "launch.check_config"}
# Steps whose launcher records its config in the run (launch.check_config compares a finished one).
CONFIG_STEPS = ("train", "pretrain")
SHOWN_CHANGES = 3  # config changes a STALE progress line names (all of them go to the job's sweep.log)
# Small files ``--collect`` copies (relative to a job's directory).
# The calibration's predictions make a collected run's operating point choosable again from its
# files (``launch.calibrate --from_predictions``, then ``launch.evaluate --rescore``).
COLLECT_FILES = ("eval/report.json", "eval/predictions.csv", "eval/detection_curve.png", "operating_point.json",
                 "calibration_predictions.csv", "held_out_predictions.csv", "config.json", "metrics.jsonl")
PROGRESS_METRICS = (("phase_accuracy", "phase acc"), ("phase_macro_recall", "macro recall"),
                    ("completion_ap", "comp AP"), ("failure_ap", "fail AP"), ("spurious_switch_rate", "switch"))


class hyper:  # noqa: N801 - a namespace, used as ``hyper.product(...)`` like big_vision's
    """Sweep combinators over lists of points (dicts of ``key -> value``)."""

    @staticmethod
    def sweep(key: str, values: Iterable[Any]) -> list[dict[str, Any]]:
        """One point per value: ``[{key: v} for v in values]``."""
        return [{key: value} for value in values]

    @staticmethod
    def fixed(key: str, value: Any) -> list[dict[str, Any]]:
        """A single point ``{key: value}`` (a one-value sweep)."""
        return [{key: value}]

    @staticmethod
    def product(sweeps: Sequence[list[dict[str, Any]]]) -> list[dict[str, Any]]:
        """The cartesian product: every combination of one point from each sweep, merged."""
        points = []
        for combination in itertools.product(*sweeps):
            merged: dict[str, Any] = {}
            for point in combination:
                clash = set(merged) & set(point)
                if clash:
                    raise ValueError(f"hyper.product: key(s) {sorted(clash)} set by two sweeps")
                merged.update(point)
            points.append(merged)
        return points

    @staticmethod
    def chainit(sweeps: Sequence[list[dict[str, Any]]]) -> list[dict[str, Any]]:
        """Concatenation: the points of every sweep, one sweep after the other."""
        return [dict(point) for sweep_points in sweeps for point in sweep_points]

    @staticmethod
    def zipit(sweeps: Sequence[list[dict[str, Any]]]) -> list[dict[str, Any]]:
        """Element-wise merge of equally long sweeps (``zip``)."""
        lengths = {len(s) for s in sweeps}
        if len(lengths) > 1:
            raise ValueError(f"hyper.zipit: sweeps of different lengths {sorted(lengths)}")
        return [hyper.product([[point] for point in combination])[0] for combination in zip(*sweeps)]


@dataclasses.dataclass(frozen=True)
class Job:
    """One unit of the sweep: a stage-1 run (``kind="stage1"``: one ``pretrain`` step) or a
    point (``kind="monitor"``: ``train``, ``calibrate``, ``evaluate``), its directory, its
    ``config.*`` overrides and the stage-1 jobs it needs."""

    name: str
    kind: str
    workdir: str
    labels: dict[str, Any]
    overrides: dict[str, Any]
    steps: tuple[tuple[str, tuple[str, ...]], ...]   # (step name, command)
    needs: tuple[str, ...] = ()

    def command(self, step: str) -> list[str]:
        return list(dict(self.steps)[step])

    @property
    def train_command(self) -> list[str]:
        return self.command("train" if self.kind == "monitor" else "pretrain")

    @property
    def eval_command(self) -> list[str]:
        return self.command("evaluate")

    @property
    def report_path(self) -> str:
        return os.path.join(self.workdir, EVAL_SUBDIR, "report.json")

    def marker(self, step: str) -> str:
        return os.path.join(self.workdir, MARKER_DIR, f"{step}.done")

    def finished(self, step: str) -> bool:
        """The step completed (its marker, and for the last steps their output, exist)."""
        if not os.path.exists(self.marker(step)):
            return False
        if step == "evaluate":
            return os.path.exists(self.report_path)
        if step == "pretrain":
            return os.path.exists(os.path.join(self.workdir, EXPORT_SUBDIR, "config.json"))
        return True


def load_sweep_module(path: str):
    """Imports a sweep file by path (``configs/study.py``) and checks what it must define."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"sweep file {path} does not exist")
    spec = importlib.util.spec_from_file_location(f"_sweep_{os.path.splitext(os.path.basename(path))[0]}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    missing = [name for name in ("get_hyper", "run_labels", "MONITOR_CONFIG", "EVAL_DATA") if not hasattr(module, name)]
    if missing:
        raise AttributeError(f"sweep file {path} does not define {missing}")
    return module


def placeholders(value: Any) -> list[str]:
    """The ``{name}`` placeholders of a string value (none for other values)."""
    if not isinstance(value, str):
        return []
    return [name for _, name, _, _ in string.Formatter().parse(value) if name]


def fill(value: Any, variables: Mapping[str, str], where: str) -> Any:
    """``value`` with ``{name}`` placeholders of a string filled from ``variables``."""
    names = placeholders(value)
    if not names:
        return value
    missing = sorted(set(names) - set(variables))
    if missing:
        raise KeyError(f"{where}: {value!r} needs --var {', '.join(f'{m}=...' for m in missing)} "
                       f"(given: {sorted(variables)})")
    return value.format(**variables)


def format_override(key: str, value: Any) -> str:
    """``("config.seed", 1)`` -> ``"--config.seed=1"``; a list/tuple of plain strings joined by
    commas (``--config.data.cameras=corner4,behindGripper``), other lists as a list literal: what
    the list flags of ``configs.common.define_config_flag`` parse."""
    if isinstance(value, (list, tuple)):
        plain = all(isinstance(item, str) and item and not set(item) & set(",[]'\" ") for item in value)
        value = ",".join(value) if plain and value else repr(list(value))
    return f"--{key}={value}"


def _needs(values: Iterable[Any], stage1_names: Iterable[str], where: str) -> tuple[str, ...]:
    """The stage-1 jobs ``values`` refer to through ``{stage1_NAME}``, in first-use order."""
    known = set(stage1_names)
    needed = []
    for value in values:
        for name in placeholders(value):
            if name.startswith(STAGE1_PREFIX):
                stage1 = name[len(STAGE1_PREFIX):]
                if stage1 not in known:
                    raise KeyError(f"{where}: {{{name}}} names no stage-1 run (STAGE1_RUNS: {sorted(known)})")
                if stage1 not in needed:
                    needed.append(stage1)
    return tuple(needed)


def _launch(module, python: str, step: str) -> list[str]:
    return [python, "-m", {**LAUNCHERS, **getattr(module, "LAUNCHERS", {})}[step]]


def sweep_variables(module, root: str, variables: Mapping[str, str] | None) -> dict[str, str]:
    """``DEFAULT_VARS`` < ``--var`` values, ``root`` and ``stage1_NAME`` (each stage-1 export)."""
    exports = {STAGE1_PREFIX + name: os.path.join(root, STAGE1_PREFIX + name, EXPORT_SUBDIR)
               for name in getattr(module, "STAGE1_RUNS", {})}
    return {**getattr(module, "DEFAULT_VARS", {}), **(variables or {}), "root": root, **exports}


def expand_stage1(module, root: str, variables: Mapping[str, str] | None = None,
                  python: str = sys.executable) -> dict[str, Job]:
    """The stage-1 jobs of ``STAGE1_RUNS`` (``ROOT/stage1_<name>``), by name."""
    specs = getattr(module, "STAGE1_RUNS", {})
    variables = sweep_variables(module, root, variables)
    jobs = {}
    for name, spec in specs.items():
        if "config" not in spec:
            raise KeyError(f"STAGE1_RUNS[{name!r}] has no 'config' (the --config of launch.pretrain)")
        workdir = os.path.join(root, STAGE1_PREFIX + name)
        run_variables = dict(variables, workdir=workdir)
        where = f"STAGE1_RUNS[{name!r}]"
        overrides = {key: fill(value, run_variables, f"{where} key {key}") for key, value in spec.items()
                     if key.startswith("config.")}
        command = [*_launch(module, python, "pretrain"), f"--config={fill(spec['config'], run_variables, where)}",
                   f"--workdir={workdir}", *(format_override(key, value) for key, value in overrides.items())]
        needs = _needs(spec.values(), specs, where)
        if name in needs:
            raise ValueError(f"{where} depends on itself")
        jobs[name] = Job(STAGE1_PREFIX + name, "stage1", workdir, {"stage1": name}, overrides,
                         (("pretrain", tuple(command)),), tuple(STAGE1_PREFIX + n for n in needs))
    return jobs


def expand(module, root: str, variables: Mapping[str, str] | None = None, python: str = sys.executable) -> list[Job]:
    """The points' jobs under ``root``, in the order of ``get_hyper`` (stage-1 jobs: ``jobs``)."""
    points = module.get_hyper(hyper)
    if not points:
        raise ValueError("the sweep has no points")
    stage1_names = list(getattr(module, "STAGE1_RUNS", {}))
    base_variables = sweep_variables(module, root, variables)
    calibrate = getattr(module, "CALIBRATE", True)
    runs, seen = [], {}
    for index, point in enumerate(points):
        labels = module.run_labels(point)
        missing = [key for key in ("method", "budget", "seed") if key not in labels]
        if missing:
            raise KeyError(f"run_labels(point {index}) lacks {missing}: {point}")
        name = f"{labels['method']}_b{labels['budget']}_s{labels['seed']}"
        if name in seen:
            raise ValueError(f"points {seen[name]} and {index} both make the run {name!r}")
        seen[name] = index
        workdir = os.path.join(root, name)
        needs = _needs(point.values(), stage1_names, f"point {index}")
        run_variables = dict(base_variables, workdir=workdir)
        overrides = {key: fill(value, run_variables, f"point {index} key {key}")
                     for key, value in point.items() if key.startswith("config.")}
        monitor_config = fill(module.MONITOR_CONFIG, run_variables, "MONITOR_CONFIG")
        train = [*_launch(module, python, "train"), f"--config={monitor_config}", f"--workdir={workdir}",
                 *(format_override(key, value) for key, value in overrides.items())]
        evaluate = [*_launch(module, python, "evaluate"), f"--checkpoint={workdir}",
                    f"--data={fill(module.EVAL_DATA, run_variables, 'EVAL_DATA')}",
                    f"--out={os.path.join(workdir, EVAL_SUBDIR)}", f"--method={labels['method']}",
                    f"--budget={labels['budget']}", f"--seed={labels['seed']}"]
        steps = [("train", tuple(train))]
        if calibrate:
            calibrate_command = [*_launch(module, python, "calibrate"), f"--checkpoint={workdir}"]
            if getattr(module, "CONFORMAL_DATA", None):
                conformal = fill(module.CONFORMAL_DATA, run_variables, "CONFORMAL_DATA")
                calibrate_command.append(f"--conformal_data={conformal}")
            steps.append(("calibrate", tuple(calibrate_command)))
        steps.append(("evaluate", tuple(evaluate)))
        runs.append(Job(name, "monitor", workdir, dict(labels), overrides, tuple(steps),
                        tuple(STAGE1_PREFIX + n for n in needs)))
    return runs


def jobs(module, root: str, variables: Mapping[str, str] | None = None, python: str = sys.executable) -> list[Job]:
    """Every job in execution order: before each point, the stage-1 jobs it needs (and theirs)
    that no earlier point needed; stage-1 runs no point needs are left out."""
    stage1 = {job.name: job for job in expand_stage1(module, root, variables, python).values()}
    ordered: list[Job] = []
    placed: set[str] = set()

    def place(name: str, chain: tuple[str, ...]):
        if name in placed:
            return
        if name in chain:
            raise ValueError(f"stage-1 runs depend on each other in a cycle: {' -> '.join(chain + (name,))}")
        for need in stage1[name].needs:
            place(need, chain + (name,))
        ordered.append(stage1[name])
        placed.add(name)

    for run in expand(module, root, variables, python):
        for need in run.needs:
            place(need, ())
        ordered.append(run)
    return ordered


def select(all_jobs: Sequence[Job], patterns: Sequence[str]) -> list[Job]:
    """The jobs whose name matches one of the ``fnmatch`` ``patterns`` (all when none), with the
    stage-1 jobs they need, in the original order."""
    if not patterns:
        return list(all_jobs)
    chosen = {job.name for job in all_jobs if any(fnmatch.fnmatchcase(job.name, p) for p in patterns)}
    if not chosen:
        raise ValueError(f"--only {list(patterns)} matches no job; jobs: {[job.name for job in all_jobs]}")
    by_name = {job.name: job for job in all_jobs}
    pending = list(chosen)
    while pending:
        for need in by_name[pending.pop()].needs:
            if need not in chosen:
                chosen.add(need)
                pending.append(need)
    return [job for job in all_jobs if job.name in chosen]


def table_command(runs: Sequence[Job], root: str, python: str = sys.executable,
                  report_dirs: Sequence[str] | None = None) -> list[str]:
    """``launch.evaluate --table`` (the evaluation launcher of the runs' own commands), writing
    ``root/table1.md``, over ``report_dirs`` (default: the monitor runs' eval directories)."""
    monitors = [run for run in runs if run.kind == "monitor"]
    launcher = monitors[0].eval_command[2] if monitors else LAUNCHERS["evaluate"]
    if report_dirs is None:
        report_dirs = [os.path.join(run.workdir, EVAL_SUBDIR) for run in monitors]
    return [python, "-m", launcher, "--table", f"--out={root}", *report_dirs]


def command_lines(all_jobs: Sequence[Job], root: str, python: str = sys.executable) -> list[str]:
    """Shell lines: one per job (its steps joined by ``&&``), then the table."""
    lines = [" && ".join(shlex.join(command) for _, command in job.steps) for job in all_jobs]
    return lines + [shlex.join(table_command(all_jobs, root, python))]


# --------------------------------------------------------------------------------------------
# Running here, resumably
# --------------------------------------------------------------------------------------------

_PR_SET_PDEATHSIG = 1


def _die_with_parent():  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:  # not Linux: the step then outlives a SIGKILLed sweep (SIGTERM still reaches it)
        pass


class Stopped(Exception):
    """SIGTERM / SIGINT reached the sweep; the running step was stopped (it resumes next time)."""


class Executor:
    """Runs jobs' steps as subprocesses, one at a time, forwarding SIGTERM / SIGINT."""

    def __init__(self, env: Mapping[str, str]):
        self.env = dict(env)
        self.child: subprocess.Popen | None = None
        self.stop_signal: int | None = None

    def _on_signal(self, signum, frame):
        del frame
        self.stop_signal = signum
        if self.child is not None and self.child.poll() is None:
            os.killpg(self.child.pid, signal.SIGTERM)

    def install(self):
        for signum in (signal.SIGTERM, signal.SIGINT):
            signal.signal(signum, self._on_signal)

    def run(self, command: Sequence[str], log_path: str) -> int:
        """Runs ``command`` (output appended to ``log_path``); its exit status (-1 from ``run_step``:
    a training that exited before its last step). Raises Stopped."""
        if self.stop_signal is not None:
            raise Stopped()
        os.makedirs(os.path.dirname(log_path), exist_ok=True)
        with open(log_path, "a") as log:
            log.write(f"\n# {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')} "
                      f"{shlex.join(command)}\n")
            log.flush()
            self.child = subprocess.Popen(list(command), stdout=log, stderr=subprocess.STDOUT, env=self.env,
                                          start_new_session=True, preexec_fn=_die_with_parent)
            try:
                while True:
                    try:
                        code = self.child.wait()
                        break
                    except InterruptedError:  # pragma: no cover - PEP 475 retries wait() itself
                        continue
            finally:
                self.child = None
        if self.stop_signal is not None:
            raise Stopped()
        return code


def _write_marker(job: Job, step: str, seconds: float, command: Sequence[str]) -> None:
    path = job.marker(step)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump({"seconds": round(seconds, 1), "command": list(command)}, f)
    os.replace(path + ".tmp", path)


def command_change(job: Job, step: str) -> str | None:
    """How the command of ``job``'s finished ``step`` differs from the one it ran with (its
    marker's), as ``-ARG, +ARG`` over the launcher and its arguments (the interpreter's path is
    not compared); None when they match or the marker recorded none."""
    try:
        with open(job.marker(step)) as f:
            before = json.load(f).get("command")
    except (OSError, ValueError, AttributeError):
        return None
    if not before:
        return None
    before, now = list(before[1:]), job.command(step)[1:]
    if before == now:
        return None
    removed = [arg for arg in before if arg not in now]
    added = [arg for arg in now if arg not in before]
    return ", ".join([*(f"-{arg}" for arg in removed), *(f"+{arg}" for arg in added)]) or "its arguments' order"


def trained_to_the_end(workdir: str) -> bool:
    """Whether a ``launch.monitor`` run logged its last step (``config.json``'s total_steps in
    ``metrics.jsonl``): a run stopped by a preemption request exits with 0 too."""
    try:
        with open(os.path.join(workdir, "config.json")) as f:
            total = int(json.load(f)["total_steps"])
        with open(os.path.join(workdir, "metrics.jsonl")) as f:
            steps = [json.loads(line).get("step") for line in f if line.strip()]
    except (OSError, ValueError, KeyError):
        return False
    return total in steps


def run_step(executor: Executor, job: Job, step: str) -> tuple[int, float]:
    """One step of ``job`` (evaluation through ``eval.partial``); (exit status, seconds)."""
    command = job.command(step)
    final = os.path.join(job.workdir, EVAL_SUBDIR)
    staging = final + PARTIAL_SUFFIX
    if step == "evaluate":
        shutil.rmtree(staging, ignore_errors=True)
        command = [f"--out={staging}" if part == f"--out={final}" else part for part in command]
    start = time.monotonic()
    code = executor.run(command, os.path.join(job.workdir, LOG_FILE))
    seconds = time.monotonic() - start
    if code == 0 and step == "train" and not trained_to_the_end(job.workdir):
        code = -1  # stopped early (e.g. SIGTERM sent to the step alone): not finished
    if code == 0:
        if step == "evaluate":
            shutil.rmtree(final, ignore_errors=True)
            os.replace(staging, final)
        _write_marker(job, step, seconds, job.command(step))
    return code, seconds


def progress_metrics(job: Job) -> str:
    """``phase acc 91.2 %, ...`` from the job's report.json ('' when it has none)."""
    if job.kind != "monitor" or not os.path.exists(job.report_path):
        return ""
    with open(job.report_path) as f:
        report = json.load(f)
    shown = [f"{label} {report[key]:.1f}" for key, label in PROGRESS_METRICS
             if isinstance(report.get(key), (int, float))]
    return " | " + ", ".join(shown) if shown else ""


def machine_lines(code_dir: str) -> list[str]:
    """The machine and code a sweep runs on: nproc, CPU model, date, commit."""
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    commit = subprocess.run(["git", "-C", code_dir, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", code_dir, "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return [f"- date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
            f"- machine: `nproc` = {os.cpu_count()}, CPU {model}, {platform.platform()}",
            f"- code: {code_dir} at commit {commit or 'unknown'}{' (with uncommitted changes)' if dirty else ''}",
            f"- python: {sys.executable}"]


def write_commands(all_jobs: Sequence[Job], root: str, python: str, argv: Sequence[str]) -> str:
    """Appends this session's machine and commands to ``ROOT/commands.md``; returns its path."""
    path = os.path.join(root, COMMANDS_FILE)
    code_dir = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(path, "a") as f:
        f.write("\n".join([f"## sweep session (`{shlex.join(argv)}`, run from {os.getcwd()})", "",
                           *machine_lines(code_dir), "", "```bash",
                           *command_lines(all_jobs, root, python), "```", "", ""]))
    return path


def write_table(executor: Executor, all_jobs: Sequence[Job], root: str, python: str) -> str | None:
    """``ROOT/table1.md`` over the evaluated runs (None when none is)."""
    evaluated = [job for job in all_jobs if job.kind == "monitor" and job.finished("evaluate")]
    if not evaluated:
        return None
    code = executor.run(table_command(evaluated, root, python), os.path.join(root, LOG_FILE))
    return os.path.join(root, TABLE_FILE) if code == 0 else None


def launcher_arguments(command: Sequence[str]) -> list[str]:
    """The arguments after ``python -m MODULE`` of a step's command."""
    return list(command[list(command).index("-m") + 2:])


def check_finished_configs(all_jobs: Sequence[Job], check_command: Sequence[str], env: Mapping[str, str]
                           ) -> dict[str, dict[str, Any]]:
    """``launch.check_config``'s verdict (``{"record", "changes", "error"}``) on every job whose
    first step (``CONFIG_STEPS``) finished before: whether its recorded config is the one its
    command resolves to now. One subprocess for all of them; {} when none finished."""
    finished = [job for job in all_jobs if job.steps[0][0] in CONFIG_STEPS and job.finished(job.steps[0][0])]
    if not finished:
        return {}
    with tempfile.TemporaryDirectory() as scratch:
        jobs_path, out_path = os.path.join(scratch, "jobs.json"), os.path.join(scratch, "result.json")
        with open(jobs_path, "w") as f:
            json.dump([{"name": job.name, "step": job.steps[0][0], "workdir": job.workdir,
                        "argv": launcher_arguments(job.steps[0][1])} for job in finished], f)
        result = subprocess.run([*check_command, f"--jobs={jobs_path}", f"--out={out_path}"], env=dict(env),
                                capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{shlex.join(check_command)} (checking the configs of {len(finished)} finished "
                               f"jobs) exited with {result.returncode}:\n{result.stderr[-2000:]}")
        with open(out_path) as f:
            return json.load(f)


def stale_reason(verdict: Mapping[str, Any] | None) -> str | None:
    """Why a finished job is not the run its command makes now (None: it is, or was not checked)."""
    if not verdict:
        return None
    if verdict.get("error"):
        return f"its command's config no longer resolves ({verdict['error']})"
    changes = list(verdict.get("changes") or [])
    if not changes:
        return None
    shown = "; ".join(changes[:SHOWN_CHANGES])
    more = f"; and {len(changes) - SHOWN_CHANGES} more" if len(changes) > SHOWN_CHANGES else ""
    return f"trained under another config than its command gives now ({shown}{more})"


def run_all(all_jobs: Sequence[Job], root: str, python: str = sys.executable, out=None,
            argv: Sequence[str] = (), check_command: Sequence[str] | None = None) -> int:
    """Runs every unfinished step here (see the module docstring); 0 when all finished, 1 when
    some failed or are stale, 143 when stopped by a signal. ``check_command`` (``launch.check_config``):
    a job finished before whose recorded config differs from its command's now is STALE: reported
    with the changes (all of them in its ``sweep.log``), counted as failed, its dependents skipped;
    it is neither skipped silently nor retrained over (its results stay until it is moved away).
    A later step (calibrate, evaluate) whose command changed since it finished (``command_change``:
    e.g. the sweep file now gives ``--conformal_data``) runs again, and so does every step after
    a step that ran."""
    out = out or sys.stdout
    os.makedirs(root, exist_ok=True)
    lock = open(os.path.join(root, LOCK_FILE), "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise RuntimeError(f"another sweep is running on {root} ({LOCK_FILE} is locked)") from None
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"),
               TF_CPP_MIN_LOG_LEVEL=os.environ.get("TF_CPP_MIN_LOG_LEVEL", "2"),
               JAX_COMPILATION_CACHE_DIR=os.environ.get("JAX_COMPILATION_CACHE_DIR",
                                                        os.path.join(root, COMPILATION_CACHE_DIR)))
    executor = Executor(env)
    executor.install()
    write_commands(all_jobs, root, python, argv or sys.argv)
    failed: set[str] = set()
    try:
        verdicts = check_finished_configs(all_jobs, check_command, env) if check_command else {}
        for index, job in enumerate(all_jobs, start=1):
            prefix = f"[{index}/{len(all_jobs)}] {job.name}:"
            blocked = [need for need in job.needs if need in failed]
            if blocked:
                failed.add(job.name)
                print(f"{prefix} skipped, needs {', '.join(blocked)} (failed)", file=out, flush=True)
                continue
            verdict = verdicts.get(job.name)
            stale = stale_reason(verdict)
            if stale:
                failed.add(job.name)
                with open(os.path.join(job.workdir, LOG_FILE), "a") as log:
                    log.write(f"\n# STALE: {stale}\n" + "".join(f"#   {c}\n" for c in verdict.get("changes") or []))
                print(f"{prefix} STALE: {stale}; move {job.workdir} away to run it again (or leave it out with "
                      "--only)", file=out, flush=True)
                continue
            parts, ran = [], False
            for step, _ in job.steps:
                first = step == job.steps[0][0]
                changed = None if first or not job.finished(step) else command_change(job, step)
                if job.finished(step) and not ran and changed is None:
                    unchecked = verdict is not None and verdict.get("record") is None and first
                    parts.append(f"{step} done before{' (no recorded config to check)' if unchecked else ''}")
                    continue
                code, seconds = run_step(executor, job, step)
                ran = True  # the steps after it read what it wrote: they run again too
                redone = f" (redone: its command changed, {changed})" if changed else ""
                if code != 0:
                    failed.add(job.name)
                    parts.append(f"{step} FAILED (exit {code}, see {os.path.join(job.workdir, LOG_FILE)}){redone}")
                    break
                parts.append(f"{step} {seconds:.0f} s{redone}")
            print(f"{prefix} {', '.join(parts)}{progress_metrics(job)}", file=out, flush=True)
            if job.kind == "monitor" and job.name not in failed and any("done before" not in p for p in parts):
                write_table(executor, all_jobs, root, python)
        table = write_table(executor, all_jobs, root, python)
    except Stopped:
        print(f"stopped by signal {executor.stop_signal}; run the same command again to resume", file=out, flush=True)
        return 143
    finally:
        lock.close()
    print(f"Table I: {table}" if table else "Table I: no evaluated run yet", file=out, flush=True)
    if failed:
        print(f"failed: {', '.join(sorted(failed))}", file=out, flush=True)
    return 1 if failed else 0


def merge_sessions(kept: str, new: str) -> str:
    """``commands.md`` text: the sweep sessions of ``kept``, then those of ``new`` it lacks."""
    def sessions(text: str) -> list[str]:
        return [part for part in re.split(r"(?m)^(?=## sweep session)", text) if part.strip()]
    have = sessions(kept)
    return "".join(have + [part for part in sessions(new) if part not in have])


def collect(all_jobs: Sequence[Job], root: str, dest: str, python: str = sys.executable) -> list[str]:
    """Copies the small files of the finished jobs into ``dest``, merges ``ROOT/commands.md``
    into ``dest``'s (sessions of earlier machines are kept), and rewrites ``dest/table1.md``
    over every run folder of ``dest`` holding a ``report.json``, so runs collected in earlier
    sessions (whose run directories are gone) stay in Table I."""
    copied = []
    for job in all_jobs:
        done = job.finished("pretrain") if job.kind == "stage1" else job.finished("evaluate")
        if not done:
            continue
        for relative in COLLECT_FILES:
            source = os.path.join(job.workdir, relative)
            if os.path.isfile(source):
                target = _collect_target(source, os.path.join(dest, job.name, os.path.basename(relative)))
                os.makedirs(os.path.dirname(target), exist_ok=True)
                shutil.copyfile(source, target)
                copied.append(target)
    os.makedirs(dest, exist_ok=True)
    commands = os.path.join(root, COMMANDS_FILE)
    if os.path.isfile(commands):
        merged = os.path.join(dest, COMMANDS_FILE)
        kept = open(merged).read() if os.path.isfile(merged) else ""
        paths.write_text_atomic(merged, merge_sessions(kept, open(commands).read()))
        copied.append(merged)
    reports = sorted(os.path.join(dest, name) for name in os.listdir(dest)
                     if os.path.isfile(os.path.join(dest, name, "report.json")))
    if reports:
        with tempfile.TemporaryDirectory() as scratch:   # the launcher's log.txt stays out of dest
            subprocess.run(table_command(all_jobs, scratch, python, reports), check=True, stdout=subprocess.DEVNULL)
            shutil.copyfile(os.path.join(scratch, TABLE_FILE), os.path.join(dest, TABLE_FILE))
        copied.append(os.path.join(dest, TABLE_FILE))
    return copied


def _collect_target(source: str, target: str) -> str:
    """``target``, or beside it ``<stem>.<YYYY-MM-DD>.<ext>`` (the source's date) when ``target``
    holds another run's file: a stage-1 run redone in a later session, on a disk that did not
    last, keeps every session's file instead of overwriting the one earlier runs started from."""
    if not os.path.isfile(target) or filecmp.cmp(source, target, shallow=False):
        return target
    stem, ext = os.path.splitext(target)
    day = datetime.datetime.fromtimestamp(os.path.getmtime(source), datetime.timezone.utc).strftime("%Y-%m-%d")
    return f"{stem}.{day}{ext}"


FLAGS = flags.FLAGS


def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("sweep", None, "Sweep file with get_hyper(hyper), e.g. configs/study.py.")
    flags.DEFINE_string("workdir", None, "Root directory; run <name> goes to ROOT/<name>.")
    flags.DEFINE_multi_string("var", [], "name=value filling {name} in the sweep's strings (repeatable).")
    flags.DEFINE_bool("run", False, "Run the commands here, one after another (resumable).")
    flags.DEFINE_bool("dry_run", False, "Only print the commands (the default without --run).")
    flags.DEFINE_string("collect", None, "Copy the finished jobs' small files to this directory.")
    flags.DEFINE_list("only", [], "Only the jobs matching these fnmatch patterns (and the stage-1 jobs they need).")
    flags.DEFINE_string("python", None, "Interpreter of the commands (default: `python` when printing, this "
                        "interpreter with --run).")


def parse_vars(items: Sequence[str]) -> dict[str, str]:
    """``["data=/x", "variant=small"]`` -> ``{"data": "/x", "variant": "small"}``."""
    variables = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--var {item!r} is not name=value")
        variables[name.strip()] = value
    return variables


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if not FLAGS.sweep or not FLAGS.workdir:
        raise app.UsageError("--sweep and --workdir are required")
    if not paths.is_local(FLAGS.workdir):  # the sweep locks, logs and marks its jobs on local disk
        raise SystemExit(f"FATAL: --workdir={FLAGS.workdir}: launch.sweep keeps its lock, logs and done markers "
                         "on this machine's disk and needs a local directory (the launchers take gs:// workdirs)")
    paths.exit_unless_writable(FLAGS.workdir, "--workdir")
    logs.setup(FLAGS.workdir)
    module = load_sweep_module(FLAGS.sweep)
    root = os.path.abspath(FLAGS.workdir)
    execute = FLAGS.run and not FLAGS.dry_run
    python = FLAGS.python or (sys.executable if execute else "python")
    all_jobs = select(jobs(module, root, parse_vars(FLAGS.var), python=python), FLAGS.only)
    logging.info("%s: %d jobs under %s", FLAGS.sweep, len(all_jobs), root)
    if FLAGS.collect:
        copied = collect(all_jobs, root, os.path.abspath(FLAGS.collect), FLAGS.python or sys.executable)
        print(f"copied {len(copied)} files to {FLAGS.collect}")
    elif execute:
        check = _launch(module, python, "check_config")
        sys.exit(run_all(all_jobs, root, python, argv=sys.argv, check_command=check))
    else:
        print("\n".join(command_lines(all_jobs, root, python)))


if __name__ == "__main__":
    define_flags()
    app.run(main)
