r"""Compares finished runs with the configs their commands resolve to now, in one process.

    python -m launch.check_config --jobs=JOBS.json --out=RESULT.json

``launch.sweep --run`` calls it before it skips a step it finished in an earlier session: a
finished run whose command now resolves to another config (a default changed in
``configs/monitor.py``, a different ``--var``) is not the run the sweep would make today.
``JOBS.json`` lists ``{"name", "step", "workdir", "argv"}`` (``step``: ``train`` for
``launch.monitor``, ``pretrain`` for ``launch.pretrain``; ``argv``: the launcher's arguments);
``RESULT.json`` maps each name to ``{"record": the recorded config file or null when the run
recorded none, "changes": ["key: recorded -> now", ...], "error": why its config did not
resolve, or null}``. Keys in ``rmjax.runs.RESUME_FREE_KEYS`` (how a run logs and saves) are
not compared. Run from where the sweep runs its commands (config paths are relative to it).
"""

from __future__ import annotations

import json
import os

from absl import app, flags

from configs import common
from rmjax import paths, runs

# The file each launcher records its config in (rmjax.runs), by sweep step.
RECORD_FILES = {"train": runs.CONFIG_FILE, "pretrain": runs.PRETRAIN_CONFIG_FILE}


def check_job(job: dict) -> dict:
    """One entry of JOBS.json -> its entry of RESULT.json."""
    step, workdir = job["step"], job["workdir"]
    if step not in RECORD_FILES:
        raise ValueError(f"job {job.get('name')!r}: step {step!r} records no config (known: {sorted(RECORD_FILES)})")
    record = os.path.join(workdir, RECORD_FILES[step])
    try:
        config = common.resolve_config(list(job["argv"]))
    except Exception as error:  # noqa: BLE001 - reported per job: the sweep names the run and the reason
        return {"record": record, "changes": [], "error": f"{type(error).__name__}: {error}"}
    changes = runs.recorded_config_changes(workdir, config, RECORD_FILES[step])
    if changes is None:
        return {"record": None, "changes": [], "error": None}
    return {"record": record, "changes": changes, "error": None}


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    with open(FLAGS.jobs) as f:
        jobs = json.load(f)
    results = {job["name"]: check_job(job) for job in jobs}
    paths.write_text_atomic(FLAGS.out, json.dumps(results, indent=1) + "\n")


FLAGS = flags.FLAGS

if __name__ == "__main__":
    flags.DEFINE_string("jobs", None, "JSON list of {name, step, workdir, argv}.", required=True)
    flags.DEFINE_string("out", None, "Where the JSON result goes.", required=True)
    app.run(main)
