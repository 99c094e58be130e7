"""Offline evaluation: the causal runner, report.json / predictions.csv, Table I and the timeline PNG.

The runner is driven by fake predictors over a small synthetic RLDS test split; its output is
checked against the episodes as generated (not as read back by the pipeline).
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from PIL import Image

from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from rmjax.data import schema
from rmjax.data.config import DataConfig
from rmjax.data.pipeline import make_eval_iterator
from rmjax.evaluation import calibration, offline, plots, report, runner
from rmjax import metrics
from rmjax.metrics import compute_report

CAMERAS = ("front", "wrist")
WINDOW, DELTA, BATCH = 4, 2, 5


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    episodes = make_synthetic_episodes(3, T=(9, 13), cameras=CAMERAS, image_size=32, seed=3)
    path = write_synthetic_dataset(tmp_path_factory.mktemp("eval_data"), splits={"test": episodes},
                                   cameras=CAMERAS, image_size=32)
    config = DataConfig(dataset_dir=path, split="test", cameras=CAMERAS, image_size=32, window=WINDOW,
                        context_delta=DELTA, batch_size=BATCH, shuffle=False, pairs=False)
    return {episode.episode_id: episode for episode in episodes}, config


def perfect_predictor(batch):
    """Reads the labels of every window position: a monitor that is always right."""
    return {"phase_probs": np.eye(schema.NUM_PHASES, dtype=np.float32)[batch["phase"]],
            "p_fail": batch["failure"].astype(np.float32), "p_comp": batch["completion"].astype(np.float32)}


def final_readout_probe(batch):
    """Right only at the final readout H-1; p_fail encodes the window's end t, p_comp its episode row."""
    phase = np.array(batch["phase"])
    phase[:, :-1] = (phase[:, :-1] + 1) % schema.NUM_PHASES
    p_fail = np.zeros(phase.shape, np.float32)
    p_fail[:, -1] = batch["timestep"][:, -1] / 100.0
    return {"phase_probs": np.eye(schema.NUM_PHASES, dtype=np.float32)[phase], "p_fail": p_fail,
            "p_comp": np.full(phase.shape, 0.25, np.float32)}


def runner_report(results):
    return compute_report([r.predictions for r in results])


def collect(config, predict_fn, **kwargs):
    iterator = make_eval_iterator(config)
    lengths = dict(zip(iterator.table.episode_ids, iterator.table.num_steps.tolist()))
    return runner.collect_episodes(iterator, predict_fn, episode_lengths=lengths, progress=False, **kwargs)


def test_runner_covers_every_timestep_once_in_order_with_a_perfect_predictor(dataset):
    episodes, config = dataset
    results = collect(config, perfect_predictor)
    assert [r.episode_id for r in results] == list(episodes)  # dataset order
    for result in results:
        truth = episodes[result.episode_id]
        e = result.predictions
        assert result.num_steps == truth.num_steps
        np.testing.assert_array_equal(e.true_phase, truth.phase)
        np.testing.assert_array_equal(e.true_fail, truth.failure)
        np.testing.assert_array_equal(e.true_comp, truth.completion)
        np.testing.assert_array_equal(e.pred_phase, truth.phase)
        assert e.is_nominal == (truth.failure_type == "none")
        assert result.phase_probs.shape == (truth.num_steps, schema.NUM_PHASES)
        # Strip frames: the frame at t of every camera, as generated.
        assert sorted(result.strip) == runner.strip_timesteps(truth.num_steps).tolist()
        for t, frame in result.strip.items():
            np.testing.assert_array_equal(frame, np.stack([truth.images[c][t] for c in CAMERAS]))
    values = runner_report(results)
    for key in ("phase_accuracy", "phase_macro_recall", "completion_ap", "failure_ap", "edit_score", "f1@50"):
        assert values[key] == pytest.approx(100.0), key
    assert values["spurious_switch_rate"] == 0.0
    assert values["num_labelled_steps"] == sum(e.num_steps for e in episodes.values())


def test_runner_takes_the_final_readout_of_the_window_ending_at_t(dataset):
    episodes, config = dataset
    results = collect(config, final_readout_probe)
    for result in results:
        truth = episodes[result.episode_id]
        np.testing.assert_array_equal(result.predictions.pred_phase, truth.phase)
        np.testing.assert_allclose(result.predictions.p_fail, np.arange(truth.num_steps) / 100.0, atol=1e-6)


def test_constant_predictor_accuracy_matches_a_count_over_the_generated_labels(dataset):
    episodes, config = dataset
    reach = schema.PHASE_TO_INDEX["reach"]

    def always_reach(batch):
        shape = batch["phase"].shape
        return {"phase_probs": np.broadcast_to(np.eye(schema.NUM_PHASES)[reach], shape + (schema.NUM_PHASES,)),
                "p_fail": np.zeros(shape), "p_comp": np.zeros(shape)}

    values = runner_report(collect(config, always_reach))
    phases = np.concatenate([e.phase for e in episodes.values()])
    assert values["phase_accuracy"] == pytest.approx(100.0 * np.mean(phases == reach))
    assert values["phase_macro_recall"] == pytest.approx(100.0 / len(np.unique(phases)))


def test_runner_rejects_bad_batches_and_predictions(dataset):
    _, config = dataset
    batches = list(make_eval_iterator(config))
    with pytest.raises(ValueError, match="exactly once, in order"):
        runner.collect_episodes([batches[1], batches[0]] + batches[2:], perfect_predictor, progress=False)
    with pytest.raises(ValueError, match="incompletely"):
        lengths = dict(zip(make_eval_iterator(config).table.episode_ids, [99, 99, 99]))
        runner.collect_episodes(batches, perfect_predictor, episode_lengths=lengths, progress=False)
    with pytest.raises(ValueError, match=r"p_fail .* shape \(5,\)"):
        runner.collect_episodes(batches, lambda b: dict(perfect_predictor(b), p_fail=np.zeros(BATCH)),
                                progress=False)
    with pytest.raises(KeyError, match="p_comp"):
        runner.collect_episodes(batches, lambda b: {"phase_probs": perfect_predictor(b)["phase_probs"],
                                                    "p_fail": b["failure"] * 1.0}, progress=False)
    with pytest.raises(ValueError, match="p_fail must be finite"):
        runner.collect_episodes(batches, lambda b: dict(perfect_predictor(b), p_fail=np.full(b["phase"].shape, np.nan)),
                                progress=False)


def test_evaluate_split_writes_report_csv_and_timelines(dataset, tmp_path):
    episodes, config = dataset
    out = offline.evaluate_split(final_readout_probe, config, str(tmp_path / "eval"), threshold=0.05,
                                 provenance={"checkpoint": "ckpt", "step": 7, "method": "robomonitor",
                                             "budget": "13", "seed": 0}, progress=False)
    with open(out.report_path) as f:
        saved = json.load(f)
    total = sum(e.num_steps for e in episodes.values())
    assert saved["num_windows"] == saved["num_labelled_steps"] == total
    assert saved["phase_accuracy"] == pytest.approx(100.0)
    assert saved["threshold"] == 0.05
    assert saved["provenance"]["step"] == 7 and saved["provenance"]["split"] == "test"
    # p_comp is constant 0.25: completion AP is the positive rate; NaN-free here, but failure
    # metrics exist because one synthetic episode fails.
    assert saved["num_failure_episodes"] == sum(e.failure_type != "none" for e in episodes.values())
    with open(out.predictions_path) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == total
    first = episodes[rows[0]["episode"]]
    assert [int(r["t"]) for r in rows[:first.num_steps]] == list(range(first.num_steps))
    assert rows[3]["true_phase"] == schema.PHASES[first.phase[3]] == rows[3]["pred_phase"]
    assert float(rows[3]["p_fail"]) == pytest.approx(0.03)
    # The confusion counts: rows true, columns predicted; the probe is right at every final readout.
    confusion = np.array(saved["phase_confusion"]["counts"])
    assert saved["phase_confusion"]["phases"] == list(schema.PHASES)
    expected = np.zeros((schema.NUM_PHASES,) * 2, int)
    for e in episodes.values():
        np.add.at(expected, (e.phase, e.phase), 1)
    np.testing.assert_array_equal(confusion, expected)
    with Image.open(out.confusion_path) as image:
        assert image.size[0] > 300 and len(np.unique(np.asarray(image.convert("RGB")).reshape(-1, 3), axis=0)) > 20
    assert len(out.timeline_paths) == len(episodes)
    for path in out.timeline_paths:
        with Image.open(path) as image:
            pixels = np.asarray(image.convert("RGB"))
        assert pixels.shape == (750, 1000, 3)
        assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 100  # lines, text and the frame strip
        assert (pixels < 128).mean() > 0.01  # not a blank canvas


def test_timeline_without_frames_has_two_panels(dataset, tmp_path):
    _, config = dataset
    iterator = make_eval_iterator(config)
    result = runner.collect_episodes(iterator, perfect_predictor, progress=False)[0]
    assert result.strip == {}
    path = plots.plot_timeline(result, str(tmp_path / "t.png"))
    with Image.open(path) as image:
        assert image.size == (1000, 500)


# ----------------------------------------------------------------------------- report / Table I


def make_report(method, budget, seed, **values):
    metrics = {"phase_accuracy": 90.0, "phase_macro_recall": 80.0, "completion_ap": 70.0, "failure_ap": 60.0,
               "spurious_switch_rate": 5.0}
    metrics.update(values)
    return {**metrics, "provenance": {"method": method, "budget": budget, "seed": seed}}


def table_rows(markdown):
    lines = markdown.strip().splitlines()
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in lines[2:]], lines[0]


def test_table_markdown_mean_std_bold_and_missing():
    reports = [
        make_report("robomonitor", "13", 0, phase_accuracy=93.0, spurious_switch_rate=6.0),
        make_report("robomonitor", "13", 1, phase_accuracy=94.0, spurious_switch_rate=5.0),
        make_report("qwen_temporal", "13", 0, phase_accuracy=86.0, spurious_switch_rate=4.0, failure_ap=float("nan")),
        make_report("qwen_temporal", "13", 1, phase_accuracy=88.0, spurious_switch_rate=5.0, failure_ap=float("nan")),
        make_report("qwen_pointwise", "13", 0, phase_accuracy=85.0, spurious_switch_rate=15.0),
        make_report("robomonitor", "25", 0, phase_accuracy=95.0),
        make_report("qwen_temporal", "25", 0, phase_accuracy=91.0, completion_ap=71.0),
    ]
    rows, header = table_rows(report.table_markdown(reports[::-1]))  # input order must not matter
    assert header.split("|")[3].strip() == "Phase Accuracy" and "Spurious Switch Rate" in header
    assert [row[:2] for row in rows] == [["13", "RoboMonitor (Ours)"], ["", "Qwen3-VL + Temporal SFT"],
                                         ["", "Qwen3-VL + Pointwise SFT"], ["25", "RoboMonitor (Ours)"],
                                         ["", "Qwen3-VL + Temporal SFT"]]
    std = np.std([93.0, 94.0], ddof=1)
    assert rows[0][2] == f"**93.50 ± {std:.2f}**"         # best accuracy of budget 13
    assert rows[1][2] == f"87.00 ± {np.std([86, 88], ddof=1):.2f}"
    assert rows[2][2] == "85.00"                            # one seed: no ±
    assert rows[1][5] == "--"                               # failure AP NaN for every seed
    assert rows[0][5] == "**60.00 ± 0.00**" and rows[2][5] == "**60.00**"   # ties are all bold
    assert rows[1][6] == f"**4.50 ± {np.std([4, 5], ddof=1):.2f}**"        # lowest switch rate is best
    assert rows[0][6] == f"5.50 ± {std:.2f}"
    assert rows[4][4] == "**71.00**" and rows[3][4] == "70.00"              # bolding is per budget
    assert [row[-1] for row in rows] == ["2", "2", "1", "1", "1"]


def test_table_rejects_duplicate_and_unlabelled_runs():
    with pytest.raises(ValueError, match="two reports for budget 13, method robomonitor, seed 0"):
        report.table_markdown([make_report("robomonitor", "13", 0), make_report("robomonitor", "13", 0)])
    with pytest.raises(ValueError, match="provenance lacks"):
        report.table_markdown([{"phase_accuracy": 1.0, "provenance": {"method": "x"}}])


def test_report_json_writes_nan_as_null_and_reads_it_back(tmp_path):
    built = report.build_report(dict(make_report("robomonitor", "13", 0), failure_ap=float("nan")), threshold=0.5,
                                provenance={"method": "robomonitor", "budget": "13", "seed": 0})
    path = report.write_report(str(tmp_path / "run" / report.REPORT_FILE), built)
    with open(path) as f:
        assert '"failure_ap": null' in f.read()
    loaded = report.load_report(str(tmp_path / "run"))
    assert math.isnan(loaded["failure_ap"]) and loaded["phase_accuracy"] == 90.0
    with pytest.raises(FileNotFoundError, match="launch.evaluate"):
        report.load_report(str(tmp_path / "missing"))


def test_table_cli_writes_table1_from_run_dirs(tmp_path):
    import os
    import subprocess
    import sys

    run_dirs = []
    for seed, accuracy in ((0, 80.0), (1, 82.0)):
        run_dir = tmp_path / f"robomonitor_b13_s{seed}" / "eval"
        report.write_report(str(run_dir / report.REPORT_FILE), report.build_report(
            make_report("robomonitor", "13", seed, phase_accuracy=accuracy), threshold=0.5,
            provenance={"method": "robomonitor", "budget": "13", "seed": seed}))
        run_dirs.append(str(run_dir))
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run([sys.executable, "-m", "launch.evaluate", "--table", f"--out={tmp_path}", *run_dirs], cwd=repo,
                   check=True, capture_output=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    rows, _ = table_rows((tmp_path / report.TABLE_FILE).read_text())
    assert rows == [["13", "RoboMonitor (Ours)", f"**81.00 ± {np.std([80, 82], ddof=1):.2f}**", "**80.00 ± 0.00**",
                     "**70.00 ± 0.00**", "**60.00 ± 0.00**", "**5.00 ± 0.00**", "2"]]


def test_diagnose_cli_draws_confusion_curves_and_accuracy_by_part_from_run_files(dataset, tmp_path):
    """Figures and both tables from a run's files; the validation predictions of
    ``calibration_predictions.csv`` (here a copy of the test ones) add a validation row."""
    import os
    import subprocess
    import sys

    episodes, config = dataset
    run_dir = tmp_path / "robomonitor_b13_s0"
    offline.evaluate_split(final_readout_probe, config, str(run_dir), threshold=0.05, plot=False, progress=False)
    records = [{"step": step, "loss": 2.0 / step, "loss_phase": 1.0 / step, "loss_fail": 0.5,
                "phase_correct": step % 8, "phase_count": 8} for step in range(25, 425, 25)]
    records.append({"step": 400, "val_loss_phase": 0.01, "val_loss_fail": 0.9, "val_phase_accuracy": 0.75})
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (run_dir / offline.CALIBRATION_PREDICTIONS_FILE).write_text((run_dir / report.PREDICTIONS_FILE).read_text())
    stage1 = tmp_path / "stage1_full"
    stage1.mkdir()
    stage1_records = [{"step": 25, "loss": 1.0, "loss_future": 0.5},
                      {"step": 50, "loss_future": 0.4, "eval_loss_future": 0.3}]
    (stage1 / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in stage1_records))
    (tmp_path / "empty").mkdir()
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def diagnose(*run_dirs):
        return subprocess.run([sys.executable, "-m", "launch.evaluate", "--diagnose", f"--out={tmp_path / 'figs'}",
                               *map(str, run_dirs)], cwd=repo, capture_output=True, text=True,
                              env=dict(os.environ, OMP_NUM_THREADS="1"))

    done = diagnose(run_dir, stage1)
    assert done.returncode == 0, done.stderr
    written = sorted(p.relative_to(tmp_path / "figs").as_posix() for p in (tmp_path / "figs").rglob("*.png"))
    assert written == ["robomonitor_b13_s0/confusion_matrix.png", "robomonitor_b13_s0/failure_onset.png",
                       "robomonitor_b13_s0/learning_curves.png", "stage1_full/learning_curves.png"]
    with Image.open(tmp_path / "figs" / "robomonitor_b13_s0" / "learning_curves.png") as image:
        assert image.size == (800, 640)  # two panels: losses, accuracies
    with Image.open(tmp_path / "figs" / "stage1_full" / "learning_curves.png") as image:
        assert image.size == (800, 320)  # stage 1: losses only
    # The probe is right at every final readout: 100 % on every part that has steps.
    table = (tmp_path / "figs" / "phase_accuracy_by_part.md").read_text().splitlines()
    assert table[0] == ("| run | nominal | failure before onset | failure from onset | near boundary | "
                        "away from boundary |")
    assert len(table) == 3 and table[2].startswith("| robomonitor_b13_s0 | 100.0 (")
    # p_fail = t / 100 at every final readout: the onset profile follows it exactly.
    episodes = report.read_predictions_csv(run_dir / report.PREDICTIONS_FILE)
    profile = metrics.failure_onset_profile(episodes)
    assert np.max(profile["failure_count"]) == sum(not e.is_nominal for e in episodes) > 0
    onset_table = (tmp_path / "figs" / "failure_onset.md").read_text().splitlines()
    assert onset_table[0].startswith("| run, split | failure episodes | p_fail before onset |")
    rows = [line.split(" | ")[0] for line in onset_table[2:]]
    assert rows == ["| robomonitor_b13_s0, test", "| robomonitor_b13_s0, validation"]
    assert onset_table[2].split(" | ")[1:] == onset_table[3].split(" | ")[1:]
    assert not (tmp_path / "figs" / "log.txt").exists()  # a summary over runs leaves no log in --out
    failed = diagnose(tmp_path / "empty")
    assert failed.returncode != 0 and "holds neither predictions.csv nor metrics.jsonl" in failed.stderr


def test_rescore_at_another_operating_point_equals_evaluating_there(dataset, tmp_path):
    """Scoring an evaluation's files again at point B (the CLI, from the run's operating_point.json)
    gives the report an evaluation at B writes, metric for metric (the CSV keeps 6 decimals of
    p_fail = t / 100: exact here), with the first report's provenance and counts; in place too."""
    import os
    import subprocess
    import sys

    from rmjax import runs

    _, config = dataset
    point_a = {"threshold": 0.05, "k": 1, "n": 1, "chosen_on": "validation"}
    point_b = {"threshold": 0.07, "k": 2, "n": 3, "chosen_on": "validation", "completion": {"threshold": 0.2, "steps": 2}}
    provenance = {"method": "robomonitor", "budget": "13", "seed": 0}
    first = offline.evaluate_split(final_readout_probe, config, tmp_path / "eval_a", operating_point=point_a,
                                   provenance=provenance, plot=False, progress=False)
    at_b = offline.evaluate_split(final_readout_probe, config, tmp_path / "eval_b", operating_point=point_b,
                                  provenance=provenance, plot=False, progress=False).report
    assert at_b["failure_detection_delay"] != first.report["failure_detection_delay"]   # the points differ
    rescored = offline.rescore_evaluation(tmp_path / "eval_a", tmp_path / "rescored", point_b,
                                          operating_point_source="B").report

    def assert_same_metrics(got, expected):
        assert set(got) == set(expected)
        for key, value in expected.items():
            if key != "provenance":
                assert got[key] == (pytest.approx(value, nan_ok=True) if isinstance(value, float) else value), key

    assert_same_metrics(rescored, at_b)
    assert rescored["provenance"] == {**first.report["provenance"], "rescored_from": str(tmp_path / "eval_a"),
                                      "operating_point_source": "B"}
    assert (tmp_path / "rescored" / report.PREDICTIONS_FILE).read_bytes() == open(first.predictions_path, "rb").read()

    # The CLI: the run the report names, its operating point now B; in place.
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text("{}")
    runs.write_operating_point(run_dir, point_b)
    saved = json.loads((tmp_path / "eval_a" / report.REPORT_FILE).read_text())
    saved["provenance"]["checkpoint"] = str(run_dir)
    (tmp_path / "eval_a" / report.REPORT_FILE).write_text(json.dumps(saved))
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run([sys.executable, "-m", "launch.evaluate", "--rescore", f"--out={tmp_path / 'eval_a'}",
                           str(tmp_path / "eval_a")], cwd=repo, capture_output=True, text=True,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert done.returncode == 0, done.stderr
    in_place = json.loads((tmp_path / "eval_a" / report.REPORT_FILE).read_text())
    assert_same_metrics(report.load_report(tmp_path / "eval_a"), report.load_report(tmp_path / "eval_b"))
    assert in_place["provenance"]["operating_point_source"] == str(run_dir / runs.OPERATING_POINT_FILE)
    assert (tmp_path / "eval_a" / offline.CURVE_FILE).exists() and (tmp_path / "eval_a" / offline.CONFUSION_FILE).exists()
    (run_dir / runs.OPERATING_POINT_FILE).unlink()
    failed = subprocess.run([sys.executable, "-m", "launch.evaluate", "--rescore", f"--out={tmp_path / 'c'}",
                             str(tmp_path / "eval_a")], cwd=repo, capture_output=True, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert failed.returncode != 0 and f"{run_dir} has no operating_point.json" in failed.stderr


def test_plot_confusion_rejects_a_mismatched_matrix(tmp_path):
    with pytest.raises(ValueError, match=r"counts must be \[K, K\] with K = 3 labels, got \(2, 2\)"):
        plots.plot_confusion(np.ones((2, 2), int), ["a", "b", "c"], str(tmp_path / "c.png"))
    with pytest.raises(ValueError, match="no loss_\\* term or accuracy"):
        plots.plot_learning_curves([{"step": 1, "grad_norm": 2.0}], str(tmp_path / "l.png"))


def test_checkpoint_argument_resolves_to_the_monitor_workdir(tmp_path):
    """One rule (``rmjax.runs.resolve``) for evaluation and export: the workdir, best/, a step."""
    from rmjax import runs

    (tmp_path / "best" / "150").mkdir(parents=True)
    (tmp_path / "checkpoints" / "100").mkdir(parents=True)
    (tmp_path / "config.json").write_text("{}")
    assert runs.resolve(str(tmp_path)) == runs.RunRef(str(tmp_path))
    assert runs.resolve(str(tmp_path / "best")) == runs.RunRef(str(tmp_path))
    assert runs.resolve(str(tmp_path / "best" / "150")) == runs.RunRef(str(tmp_path), "best", 150)
    assert runs.resolve(str(tmp_path / "checkpoints" / "100")) == runs.RunRef(str(tmp_path), "checkpoints", 100)
    with pytest.raises(FileNotFoundError, match="neither a launch.monitor workdir"):
        runs.resolve(str(tmp_path / "best" / "150" / "x" / "y"))


def test_evaluate_split_reports_failure_detection_at_the_operating_point(dataset, tmp_path):
    """The k-of-n rule of operating_point.json gives the detection metrics; the curve PNG is written."""
    _, config = dataset
    point = {"threshold": 0.05, "k": 2, "n": 3, "target_false_alarms_per_episode": 0.1, "chosen_on": "validation",
             "candidates": [{"k": 1, "n": 1}], "completion": {"threshold": 0.5, "steps": 2}}
    out = offline.evaluate_split(final_readout_probe, config, str(tmp_path / "eval"), operating_point=point,
                                 provenance={"method": "robomonitor", "budget": "13", "seed": 0}, progress=False)
    episodes = [r.predictions for r in collect(config, final_readout_probe)]
    expected = compute_report(episodes, alarms=[calibration.alarm_sequence(e.p_fail, point) for e in episodes])
    plain = compute_report(episodes, threshold=0.05)
    with open(out.report_path) as f:
        saved = json.load(f)
    for key in ("failure_detection_recall", "failure_detection_delay", "false_alarms_per_nominal_episode",
                "false_alarm_episode_rate"):
        assert saved[key] == pytest.approx(expected[key], nan_ok=True), key
    completion = calibration.completion_metrics(episodes, point["completion"])
    assert {key: saved[key] for key in calibration.COMPLETION_KEYS} == pytest.approx(completion, nan_ok=True)
    # p_fail = t / 100 >= 0.05 from t = 5; 2 of 3 steps delays the first alarm to t = 6.
    assert saved["failure_detection_delay"] != plain["failure_detection_delay"]
    assert saved["operating_point"] == {key: value for key, value in point.items() if key != "candidates"}
    assert saved["threshold"] == 0.05 and saved["phase_accuracy"] == pytest.approx(100.0)
    with Image.open(out.curve_path) as image:
        pixels = np.asarray(image.convert("RGB"))
    assert out.curve_path.endswith(offline.CURVE_FILE) and (pixels < 128).mean() > 0.01
    summary = report.summary_markdown(saved)
    assert "2 of the last 3 steps with p_fail >= 0.0500" in summary
    assert "p_comp >= 0.5000 for 2 steps in a row" in summary and "| premature_per_episode |" in summary
