r"""Expands a big_vision style sweep file into training + evaluation runs, then Table I.

    python -m launch.sweep --sweep=configs/study.py --workdir=ROOT \
        --var=data=/data/metaworld --var=stage1=/runs/pretrain/export [--run] [--dry_run]

A sweep file defines ``get_hyper(hyper)``, returning a list of points (dicts) built with the
``hyper`` helpers below (``product``, ``sweep``, ``fixed``, ``chainit``, ``zipit``, as in
big_vision's sweeps), ``run_labels(point) -> {"method", "budget", "seed"}``, ``SFT_CONFIG``
(the ``--config`` of ``launch.sft``) and ``EVAL_DATA`` (the held-out RLDS directory).
Keys of a point that start with ``config.`` become ``--config.KEY=VALUE`` overrides of the
training config; other keys are labels (e.g. ``method``) for naming only. String values may
hold ``{name}`` placeholders filled from ``--var name=value``, ``{root}`` (ROOT) and
``{workdir}`` (the run's directory); a sweep file may set defaults in ``DEFAULT_VARS``.

Each point becomes the run ``ROOT/<method>_b<budget>_s<seed>``: one ``launch.sft`` command,
one ``launch.evaluate`` command (into ``<run>/eval``), and at the end one ``launch.evaluate
--table`` over all runs writing ``ROOT/table1.md``. Without ``--run`` (or with
``--dry_run``) the commands are printed, one line each, for a cluster scheduler; with
``--run`` they run here one after another (a run whose ``eval/report.json`` exists is
skipped, so a re-run resumes; ``launch.sft`` itself resumes from its checkpoints).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import itertools
import os
import shlex
import string
import subprocess
import sys
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from absl import app, flags, logging

from rmjax import logs

EVAL_SUBDIR = "eval"
TABLE_FILE = "table1.md"  # = rmjax.evaluation.report.TABLE_FILE (not imported: keeps this CLI light)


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
class Run:
    """One point of the sweep: its name, directory, overrides and the commands that run it."""

    name: str
    workdir: str
    labels: dict[str, Any]
    overrides: dict[str, Any]
    train_command: list[str]
    eval_command: list[str]

    @property
    def report_path(self) -> str:
        return os.path.join(self.workdir, EVAL_SUBDIR, "report.json")


def load_sweep_module(path: str):
    """Imports a sweep file by path (``configs/study.py``) and checks what it must define."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"sweep file {path} does not exist")
    spec = importlib.util.spec_from_file_location(f"_sweep_{os.path.splitext(os.path.basename(path))[0]}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    missing = [name for name in ("get_hyper", "run_labels", "SFT_CONFIG", "EVAL_DATA") if not hasattr(module, name)]
    if missing:
        raise AttributeError(f"sweep file {path} does not define {missing}")
    return module


def fill(value: Any, variables: Mapping[str, str], where: str) -> Any:
    """``value`` with ``{name}`` placeholders of a string filled from ``variables``."""
    if not isinstance(value, str):
        return value
    names = [name for _, name, _, _ in string.Formatter().parse(value) if name]
    missing = sorted(set(names) - set(variables))
    if missing:
        raise KeyError(f"{where}: {value!r} needs --var {', '.join(f'{m}=...' for m in missing)} "
                       f"(given: {sorted(variables)})")
    return value.format(**variables)


def format_override(key: str, value: Any) -> str:
    """``("config.seed", 1)`` -> ``"--config.seed=1"``; a list/tuple as a tuple literal
    (``--config.data.cameras=('corner', 'corner4')``, what ml_collections parses for tuple fields)."""
    if isinstance(value, (list, tuple)):
        value = repr(tuple(value))
    return f"--{key}={value}"


def expand(module, root: str, variables: Mapping[str, str] | None = None, python: str = sys.executable) -> list[Run]:
    """The runs of a sweep module under ``root``, in the order of ``get_hyper``."""
    points = module.get_hyper(hyper)
    if not points:
        raise ValueError("the sweep has no points")
    runs, seen = [], {}
    base_variables = {**getattr(module, "DEFAULT_VARS", {}), **(variables or {}), "root": root}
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
        run_variables = dict(base_variables, workdir=workdir)
        overrides = {key: fill(value, run_variables, f"point {index} key {key}")
                     for key, value in point.items() if key.startswith("config.")}
        sft_config = fill(module.SFT_CONFIG, run_variables, "SFT_CONFIG")
        train = [python, "-m", "launch.sft", f"--config={sft_config}", f"--workdir={workdir}",
                 *(format_override(key, value) for key, value in overrides.items())]
        evaluate = [python, "-m", "launch.evaluate", f"--checkpoint={workdir}",
                    f"--data={fill(module.EVAL_DATA, run_variables, 'EVAL_DATA')}",
                    f"--out={os.path.join(workdir, EVAL_SUBDIR)}", f"--method={labels['method']}",
                    f"--budget={labels['budget']}", f"--seed={labels['seed']}"]
        runs.append(Run(name, workdir, dict(labels), overrides, train, evaluate))
    return runs


def table_command(runs: Sequence[Run], root: str, python: str = sys.executable) -> list[str]:
    """``launch.evaluate --table`` over every run's eval directory, writing ``root/table1.md``."""
    return [python, "-m", "launch.evaluate", "--table", f"--out={root}",
            *(os.path.join(run.workdir, EVAL_SUBDIR) for run in runs)]


def command_lines(runs: Sequence[Run], root: str, python: str = sys.executable) -> list[str]:
    """Shell lines: each run's training and evaluation joined by ``&&``, then the table."""
    lines = [f"{shlex.join(run.train_command)} && {shlex.join(run.eval_command)}" for run in runs]
    return lines + [shlex.join(table_command(runs, root, python))]


def run_sequentially(runs: Sequence[Run], root: str, python: str = sys.executable) -> str:
    """Trains and evaluates each run here (skipping evaluated ones), then writes the table."""
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"),
               TF_CPP_MIN_LOG_LEVEL=os.environ.get("TF_CPP_MIN_LOG_LEVEL", "2"))
    for index, run in enumerate(runs, start=1):
        if os.path.exists(run.report_path):
            logging.info("[%d/%d] %s: %s exists, skipped", index, len(runs), run.name, run.report_path)
            continue
        for command in (run.train_command, run.eval_command):
            logging.info("[%d/%d] %s: %s", index, len(runs), run.name, shlex.join(command))
            subprocess.run(command, check=True, env=env)
    subprocess.run(table_command(runs, root, python), check=True, env=env)
    return os.path.join(root, TABLE_FILE)


FLAGS = flags.FLAGS


def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("sweep", None, "Sweep file with get_hyper(hyper), e.g. configs/study.py.")
    flags.DEFINE_string("workdir", None, "Root directory; run <name> goes to ROOT/<name>.")
    flags.DEFINE_multi_string("var", [], "name=value filling {name} in the sweep's strings (repeatable).")
    flags.DEFINE_bool("run", False, "Run the commands here, one after another.")
    flags.DEFINE_bool("dry_run", False, "Only print the commands (the default without --run).")
    flags.DEFINE_string("python", None, "Interpreter of the commands (default: `python` when printing, this "
                        "interpreter with --run).")


def parse_vars(items: Sequence[str]) -> dict[str, str]:
    """``["data=/x", "stage1=/y"]`` -> ``{"data": "/x", "stage1": "/y"}``."""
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
    logs.setup(FLAGS.workdir)
    module = load_sweep_module(FLAGS.sweep)
    root = os.path.abspath(FLAGS.workdir)
    execute = FLAGS.run and not FLAGS.dry_run
    python = FLAGS.python or (sys.executable if execute else "python")
    runs = expand(module, root, parse_vars(FLAGS.var), python=python)
    logging.info("%s: %d runs under %s", FLAGS.sweep, len(runs), root)
    if execute:
        print(f"Table I: {run_sequentially(runs, root, python)}")
    else:
        print("\n".join(command_lines(runs, root, python)))


if __name__ == "__main__":
    define_flags()
    app.run(main)
