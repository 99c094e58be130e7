"""The study sweep: hyper products expand into the study's stage-1 runs and 18 monitor runs
(names, dependencies, commands, methods), and ``--run`` is resumable: stopped by SIGTERM or
killed with SIGKILL mid-step, a re-run skips the finished steps and completes (fake
launchers stand in for training, so this takes seconds)."""

from __future__ import annotations

import collections
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from configs import monitor as monitor_configs
from configs import pretrain as pretrain_configs
from launch import sweep
from launch.sweep import hyper
from rmjax.models.monitor import method_name

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STUDY = os.path.join(REPO, "configs", "study.py")
VARS = {"data": "/bench"}


def test_hyper_combinators():
    assert hyper.sweep("a", [1, 2]) == [{"a": 1}, {"a": 2}]
    assert hyper.product([hyper.sweep("a", [1, 2]), hyper.fixed("b", "x"), hyper.sweep("c", [3, 4])]) == [
        {"a": 1, "b": "x", "c": 3}, {"a": 1, "b": "x", "c": 4}, {"a": 2, "b": "x", "c": 3},
        {"a": 2, "b": "x", "c": 4}]
    assert hyper.chainit([hyper.sweep("a", [1]), hyper.sweep("b", [2, 3])]) == [{"a": 1}, {"b": 2}, {"b": 3}]
    assert hyper.zipit([hyper.sweep("a", [1, 2]), hyper.sweep("b", [3, 4])]) == [{"a": 1, "b": 3}, {"a": 2, "b": 4}]
    with pytest.raises(ValueError, match="set by two sweeps"):
        hyper.product([hyper.fixed("a", 1), hyper.fixed("a", 2)])
    with pytest.raises(ValueError, match="different lengths"):
        hyper.zipit([hyper.sweep("a", [1, 2]), hyper.sweep("b", [3])])


def test_study_expands_into_its_stage1_and_monitor_runs(tmp_path):
    jobs = sweep.jobs(sweep.load_sweep_module(STUDY), str(tmp_path), VARS, python="python")
    runs = [job for job in jobs if job.kind == "monitor"]
    cells = collections.Counter((run.labels["method"], run.labels["budget"]) for run in runs)
    assert cells == {("robomonitor", "13"): 2, ("robomonitor", "25"): 2, ("qwen_temporal", "13"): 2,
                     ("qwen_temporal", "25"): 2, ("qwen_pointwise", "13"): 2, ("random_temporal", "13"): 2,
                     ("robomonitor_nofusion", "13"): 2, ("robomonitor_noinv", "13"): 2,
                     ("robomonitor_nomask", "13"): 2}
    names = [job.name for job in jobs]
    # Each stage-1 run comes once, right before the first run that needs it; seed 0 of the
    # main comparison first.
    assert names[:4] == ["stage1_generic", "stage1_full", "robomonitor_b13_s0", "robomonitor_b25_s0"]
    assert names.index("stage1_noinv") == names.index("robomonitor_noinv_b13_s0") - 1
    assert sorted(n for n in names if n.startswith("stage1_")) == [
        "stage1_full", "stage1_generic", "stage1_noinv", "stage1_nomask"]
    assert len(names) == len(set(names)) == 22
    by_name = {job.name: job for job in jobs}
    assert by_name["stage1_full"].needs == ("stage1_generic",)
    assert by_name["random_temporal_b13_s0"].needs == ()
    generic = by_name["stage1_generic"].train_command
    assert generic[:5] == ["python", "-m", "launch.pretrain", "--config=configs/pretrain.py:small,objectives=mask",
                           f"--workdir={tmp_path}/stage1_generic"]
    assert "--config.data.dataset_dir=/bench/pretrain/1.0.0" in generic
    assert f"--config.init.vision_tower={tmp_path}/stage1_generic/export" in by_name["stage1_full"].train_command
    ours = by_name["robomonitor_b25_s1"]
    assert [step for step, _ in ours.steps] == ["train", "calibrate", "evaluate"]
    assert ours.train_command[:5] == ["python", "-m", "launch.monitor", "--config=configs/monitor.py:small",
                                      f"--workdir={tmp_path}/robomonitor_b25_s1"]
    assert "--config.data.label_budget=25" in ours.train_command and "--config.seed=1" in ours.train_command
    assert "--config.data.cameras=corner4,behindGripper" in ours.train_command
    assert f"--config.init.pretrained_branch={tmp_path}/stage1_full/export" in ours.train_command
    assert ours.command("calibrate") == ["python", "-m", "launch.calibrate", f"--checkpoint={ours.workdir}",
                                         "--conformal_data=/bench/calibration/1.0.0"]
    assert ours.eval_command[-4:] == [f"--out={ours.workdir}/eval", "--method=robomonitor", "--budget=25", "--seed=1"]
    lines = sweep.command_lines(jobs, str(tmp_path), "python")
    assert len(lines) == 23 and lines[-1].startswith(f"python -m launch.evaluate --table --out={tmp_path} ")
    assert lines[-1].count("/eval") == 18


def test_each_point_configures_its_method(tmp_path):
    """Applied to configs/monitor.py, a point's overrides give the method it is labelled with
    (the stage-1 document its export would have: the objectives of that stage-1 run)."""
    module = sweep.load_sweep_module(STUDY)
    stage1 = sweep.expand_stage1(module, str(tmp_path), VARS)
    documents = {}
    for name, job in stage1.items():
        config_arg = job.train_command[3].split(":", 1)[1]
        documents[os.path.join(job.workdir, "export")] = {
            "pretrain": {"objectives": list(pretrain_configs.get_config(config_arg).model.objectives)}}
    for run in sweep.expand(module, str(tmp_path), VARS):
        config = monitor_configs.get_config("tiny")
        for key, value in run.overrides.items():
            *parents, leaf = key.split(".")[1:]
            node = config
            for parent in parents:
                node = node[parent]
            assert leaf in node, f"{key} is not a field of configs/monitor.py"
            node[leaf] = value
        export = config.init.pretrained_branch or config.init.vision_tower
        assert method_name(config, documents.get(export)) == run.labels["method"], run.name
        assert config.data.label_budget == run.labels["budget"] and config.seed == run.labels["seed"]


def test_only_keeps_the_matching_jobs_and_their_stage1_runs(tmp_path):
    all_jobs = sweep.jobs(sweep.load_sweep_module(STUDY), str(tmp_path), VARS)
    assert [job.name for job in sweep.select(all_jobs, ["random_*"])] == ["random_temporal_b13_s0",
                                                                          "random_temporal_b13_s1"]
    assert [job.name for job in sweep.select(all_jobs, ["robomonitor_noinv_b13_s1"])] == [
        "stage1_generic", "stage1_noinv", "robomonitor_noinv_b13_s1"]
    with pytest.raises(ValueError, match="matches no job"):
        sweep.select(all_jobs, ["nothing*"])


def test_overrides_are_formatted_for_the_config_flags():
    assert sweep.format_override("config.seed", 1) == "--config.seed=1"
    assert sweep.format_override("config.loss.pointwise", True) == "--config.loss.pointwise=True"
    assert sweep.format_override("config.data.cameras", ["corner", "corner4"]) == "--config.data.cameras=corner,corner4"
    assert sweep.format_override("config.x", [["a", "b"]]) == "--config.x=[['a', 'b']]"


def test_missing_variable_and_unknown_stage1_are_named(tmp_path):
    with pytest.raises(KeyError, match="--var data=..."):
        sweep.jobs(sweep.load_sweep_module(STUDY), str(tmp_path), {})
    module = _fake_sweep_module(tmp_path, points=[("m", "{stage1_missing}")])
    with pytest.raises(KeyError, match="names no stage-1 run"):
        sweep.jobs(sweep.load_sweep_module(module), str(tmp_path / "root"), {})


def test_cli_prints_one_line_per_job(tmp_path):
    out = subprocess.run([sys.executable, "-m", "launch.sweep", f"--sweep={STUDY}", f"--workdir={tmp_path}",
                          "--var=data=/bench", "--dry_run"], cwd=REPO, capture_output=True,
                         text=True, check=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 23 and all(line.startswith("python -m launch.") for line in lines)


# --------------------------------------------------------------------------------------------
# --run: resumable (fake launchers)
# --------------------------------------------------------------------------------------------

FAKE_LAUNCHER = textwrap.dedent('''
    """Stands in for launch.pretrain / monitor / calibrate / evaluate: writes what they leave."""
    import json, os, signal, sys, time

    args = dict(arg[2:].split("=", 1) for arg in sys.argv[1:] if "=" in arg)
    slow = os.environ.get("FAKE_SLOW_STEP", "")

    def stopped(signum, frame):
        open(os.environ["FAKE_TERMINATED"], "a").write(step + "\\n")
        sys.exit(143)

    signal.signal(signal.SIGTERM, stopped)
    if "--table" in sys.argv:
        step = "table"
        with open(os.path.join(args["out"], "table1.md"), "w") as f:
            f.write("".join(f"| {path} |\\n" for path in sys.argv[3:]))
        sys.exit(0)
    if "jobs" in args:  # launch.check_config: a job is stale when its arguments changed since it ran
        verdicts = {}
        for job in json.load(open(args["jobs"])):
            recorded = os.path.join(job["workdir"], "fake_argv.json")
            before = json.load(open(recorded)) if os.path.exists(recorded) else None
            verdicts[job["name"]] = {"record": recorded if before is not None else None, "error": None,
                                     "changes": [f"argv: {before} -> {job['argv']}"] if before not in (None, job["argv"]) else []}
        json.dump(verdicts, open(args["out"], "w"))
        sys.exit(0)
    if "data" in args:
        step, out, name = "evaluate", args["out"], os.path.basename(args["checkpoint"])
    elif "workdir" in args:
        step, out = ("pretrain" if "pretrain" in args["config"] else "train"), args["workdir"]
        name = os.path.basename(out)
    else:
        step, out = "calibrate", args["checkpoint"]
        name = os.path.basename(out)
    os.makedirs(out, exist_ok=True)
    if step in ("pretrain", "train"):
        json.dump(sys.argv[1:], open(os.path.join(out, "fake_argv.json"), "w"))
    open(os.path.join(out, "compilation_cache"), "w").write(os.environ.get("JAX_COMPILATION_CACHE_DIR", ""))
    with open(os.environ["FAKE_CALLS"], "a") as f:
        f.write(f"{step} {name}\\n")
    if step == slow and not os.path.exists(os.environ["FAKE_TERMINATED"]):
        open(os.path.join(out, "started"), "w").close()
        time.sleep(60)
    if step == "pretrain":
        os.makedirs(os.path.join(out, "export"), exist_ok=True)
        json.dump({}, open(os.path.join(out, "export", "config.json"), "w"))
    elif step == "evaluate":
        json.dump({"phase_accuracy": 50.0, "provenance": {}}, open(os.path.join(out, "report.json"), "w"))
    elif step == "train":
        json.dump({"total_steps": 2}, open(os.path.join(out, "config.json"), "w"))
        open(os.path.join(out, "metrics.jsonl"), "w").write('{"step": 1}\\n{"step": 2}\\n')
    elif step == "calibrate":
        json.dump({"threshold": 0.5, "k": 1, "n": 1}, open(os.path.join(out, "operating_point.json"), "w"))
        open(os.path.join(out, "calibration_predictions.csv"), "w").write("episode,t\\n")
''')


def _fake_sweep_module(tmp_path, points=(("a", "{stage1_s}"), ("b", "{stage1_s}")), conformal=None) -> str:
    (tmp_path / "fake_launch.py").write_text(FAKE_LAUNCHER)
    path = tmp_path / "fake_study.py"
    path.write_text(textwrap.dedent(f'''
        CONFORMAL_DATA = {conformal!r}
        MONITOR_CONFIG = "configs/monitor.py:tiny"
        EVAL_DATA = "/test"
        LAUNCHERS = {{"pretrain": "fake_launch", "train": "fake_launch", "calibrate": "fake_launch",
                      "evaluate": "fake_launch", "check_config": "fake_launch"}}
        STAGE1_RUNS = {{"s": {{"config": "configs/pretrain.py:tiny"}}}}

        def get_hyper(hyper):
            return hyper.chainit([hyper.product([hyper.fixed("method", m), hyper.fixed("config.init.x", e),
                                                 hyper.fixed("config.seed", 0), hyper.fixed("config.b", "13")])
                                  for m, e in {list(points)!r}])

        def run_labels(point):
            return {{"method": point["method"], "budget": point["config.b"], "seed": point["config.seed"]}}
    '''))
    return str(path)


def _sweep(tmp_path, root, slow="", points=(("a", "{stage1_s}"), ("b", "{stage1_s}")), conformal=None):
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{REPO}", FAKE_CALLS=str(tmp_path / "calls"),
               FAKE_TERMINATED=str(tmp_path / "terminated"), FAKE_SLOW_STEP=slow, OMP_NUM_THREADS="1")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # tests/conftest.py's: the sweep then picks ROOT/jax_cache
    return subprocess.Popen([sys.executable, "-m", "launch.sweep", f"--sweep={_fake_sweep_module(tmp_path, points, conformal)}",
                             f"--workdir={root}", "--run"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(path, process, timeout=120):
    deadline = time.monotonic() + timeout
    while not os.path.exists(path):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, f"{path} did not appear"
        time.sleep(0.2)


def _calls(tmp_path):
    return (tmp_path / "calls").read_text().splitlines() if (tmp_path / "calls").exists() else []


@pytest.mark.parametrize("kill", [signal.SIGTERM, signal.SIGKILL])
def test_run_resumes_after_being_stopped_mid_step(tmp_path, kill):
    root = tmp_path / "root"
    process = _sweep(tmp_path, root, slow="calibrate")
    _wait_for(root / "a_b13_s0" / "started", process)     # stage 1 and a's training are done
    process.send_signal(kill)
    out, _ = process.communicate(timeout=60)
    deadline = time.monotonic() + 30  # the running step got SIGTERM (forwarded, or PR_SET_PDEATHSIG)
    # The step's SIGTERM handler creates the file, then writes its name: wait for the name.
    while not ((tmp_path / "terminated").exists() and (tmp_path / "terminated").read_text()):
        assert time.monotonic() < deadline, "the running step outlived the sweep"
        time.sleep(0.2)
    assert (tmp_path / "terminated").read_text().split() == ["calibrate"]
    if kill == signal.SIGTERM:
        assert process.returncode == 143 and "run the same command again to resume" in out
    assert _calls(tmp_path) == ["pretrain stage1_s", "train a_b13_s0", "calibrate a_b13_s0"]

    process = _sweep(tmp_path, root)
    out, err = process.communicate(timeout=120)
    assert process.returncode == 0, out + err
    lines = out.strip().splitlines()
    assert lines[0].startswith("[1/3] stage1_s: pretrain done before")
    assert lines[1].startswith("[2/3] a_b13_s0: train done before, calibrate ") and "phase acc 50.0" in lines[1]
    assert lines[2].startswith("[3/3] b_b13_s0: train ")
    assert _calls(tmp_path)[3:] == ["calibrate a_b13_s0", "evaluate a_b13_s0", "train b_b13_s0",
                                    "calibrate b_b13_s0", "evaluate b_b13_s0"]
    assert json.loads((root / "b_b13_s0" / "eval" / "report.json").read_text())["phase_accuracy"] == 50.0
    # every step compiles through one persistent cache under ROOT
    assert (root / "b_b13_s0" / "compilation_cache").read_text() == str(root / "jax_cache")
    assert not (root / "b_b13_s0" / "eval.partial").exists()
    assert (root / "table1.md").read_text().count("/eval") == 2
    commands = (root / "commands.md").read_text()
    assert commands.count("## sweep session") == 2 and "`nproc` =" in commands and "commit" in commands

    process = _sweep(tmp_path, root)  # all done: nothing runs again
    out, _ = process.communicate(timeout=120)
    assert process.returncode == 0 and len(_calls(tmp_path)) == 8


def test_a_finished_run_whose_command_now_gives_another_config_is_reported_stale(tmp_path):
    """A finished job is skipped only while its command still makes the run it recorded: one
    whose config changed since (here its init export) is reported STALE, counted as failed and
    neither kept silently nor trained over; the unchanged one is skipped as before."""
    root = tmp_path / "root"
    out, err = _sweep(tmp_path, root).communicate(timeout=120)
    assert "STALE" not in out, out + err
    calls = len(_calls(tmp_path))
    process = _sweep(tmp_path, root, points=(("a", "{stage1_s}/elsewhere"), ("b", "{stage1_s}")))
    out, err = process.communicate(timeout=120)
    lines = out.strip().splitlines()
    assert process.returncode == 1, out + err
    assert lines[0].startswith("[1/3] stage1_s: pretrain done before")
    assert lines[1].startswith("[2/3] a_b13_s0: STALE: trained under another config than its command gives now (argv:")
    assert "elsewhere" in lines[1] and f"move {root / 'a_b13_s0'} away" in lines[1]
    assert lines[2].startswith("[3/3] b_b13_s0: train done before, calibrate done before, evaluate done before")
    assert lines[-1] == "failed: a_b13_s0" and len(_calls(tmp_path)) == calls   # nothing ran again
    assert "# STALE:" in (root / "a_b13_s0" / "sweep.log").read_text()


def test_a_later_step_whose_command_changed_runs_again_with_the_steps_after_it(tmp_path):
    """A finished run whose calibration command changed since (the sweep file now names held-out
    nominal runs) is calibrated again with the new command and then evaluated again (the
    evaluation reads the operating point); its training is kept. Once redone, nothing runs again."""
    root = tmp_path / "root"
    out, err = _sweep(tmp_path, root).communicate(timeout=120)
    assert "redone" not in out, out + err
    calls = len(_calls(tmp_path))
    process = _sweep(tmp_path, root, conformal="/held_out")
    out, err = process.communicate(timeout=120)
    assert process.returncode == 0, out + err
    lines = out.strip().splitlines()
    assert lines[0].startswith("[1/3] stage1_s: pretrain done before")
    for line, name in zip(lines[1:3], ("[2/3] a_b13_s0", "[3/3] b_b13_s0")):
        assert line.startswith(f"{name}: train done before, calibrate "), line
        assert "s (redone: its command changed, +--conformal_data=/held_out), evaluate " in line, line
    assert _calls(tmp_path)[calls:] == ["calibrate a_b13_s0", "evaluate a_b13_s0",
                                        "calibrate b_b13_s0", "evaluate b_b13_s0"]
    marker = json.loads((root / "a_b13_s0" / ".sweep" / "calibrate.done").read_text())
    assert marker["command"][-1] == "--conformal_data=/held_out"
    calls = len(_calls(tmp_path))
    out, err = _sweep(tmp_path, root, conformal="/held_out").communicate(timeout=120)
    assert "redone" not in out and len(_calls(tmp_path)) == calls, out + err
    assert "calibrate done before, evaluate done before" in out.splitlines()[1]


def test_collect_merges_runs_and_sessions_of_earlier_machines(tmp_path, monkeypatch):
    """A study spread over sessions whose disks do not last: a run collected before (its run
    directory gone) stays in Table I, and commands.md keeps the earlier machine's session."""
    root = tmp_path / "root"
    process = _sweep(tmp_path, root)
    out, err = process.communicate(timeout=120)
    assert process.returncode == 0, out + err
    dest = tmp_path / "collected"
    (dest / "old_b13_s1").mkdir(parents=True)
    (dest / "old_b13_s1" / "report.json").write_text(json.dumps({"phase_accuracy": 40.0}))
    earlier = "## sweep session (`earlier`, run from /elsewhere)\n\n- machine: another\n\n"
    (dest / "commands.md").write_text(earlier)
    (dest / "b_b13_s0").mkdir()
    (dest / "b_b13_s0" / "metrics.jsonl").write_text('{"step": 7}\n')   # another session's run of b
    monkeypatch.setenv("PYTHONPATH", f"{tmp_path}{os.pathsep}{REPO}")  # the fake --table launcher
    monkeypatch.chdir(REPO)
    module = sweep.load_sweep_module(_fake_sweep_module(tmp_path))
    for _ in range(2):  # collecting twice changes nothing
        copied = sweep.collect(sweep.jobs(module, str(root), {}), str(root), str(dest))
    assert (dest / "a_b13_s0" / "report.json").exists() and (dest / "a_b13_s0" / "operating_point.json").exists()
    assert (dest / "a_b13_s0" / "calibration_predictions.csv").exists()   # the point can be chosen again
    assert all(path.startswith(str(dest)) for path in copied)
    table = (dest / "table1.md").read_text().splitlines()
    assert table == [f"| {dest / name} |" for name in ("a_b13_s0", "b_b13_s0", "old_b13_s1")]
    commands = (dest / "commands.md").read_text()
    assert commands.startswith(earlier) and commands.count("## sweep session") == 2
    assert commands.endswith((root / "commands.md").read_text())
    assert (dest / "b_b13_s0" / "metrics.jsonl").read_text() == '{"step": 7}\n'      # kept, and beside it:
    dated = [path.name for path in (dest / "b_b13_s0").glob("metrics.*.jsonl")]
    assert len(dated) == 1 and (dest / "b_b13_s0" / dated[0]).read_text() == (root / "b_b13_s0" / "metrics.jsonl").read_text()
    assert not (dest / "log.txt").exists()
