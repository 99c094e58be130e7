"""The phase-progress alarm (``rmjax.evaluation.progress``) and its place in the calibrated rule.

The regression count is compared with a loop written from the module docstring (exact
integers); the calibration is checked on synthetic validation sets where the answer is known:
failures whose p_fail looks nominal but whose phase goes back are caught only with the progress
alarm, and a progress alarm that fires on nominal runs is never chosen. The streaming monitor's
``alarm`` is compared with the offline ``episode_alarms`` over the same outputs.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from rmjax import metrics
from rmjax.data.schema import PHASE_TO_INDEX, PHASES
from rmjax.evaluation import calibration, progress
from rmjax.serve import StreamingMonitor
from rmjax.serve.bundle import load_bundle
from tiny_monitor import export_tiny_bundle, tiny_monitor

TASK = "pick up the puck and place it"
RANKS = {"reach": 0.0, "pick": 0.3, "transport": 0.6, "place": 0.9}


def loop_runs(phases, ranks, hold):
    """At t: the highest rank among phases predicted for ``hold`` steps in a row up to t; count
    the steps in a row, ending at t, whose rank is below the highest reached by then."""
    out = []
    for t in range(len(phases)):
        count = 0
        for s in range(t, -1, -1):
            best = -np.inf   # the bar at step s: phases reached up to s
            for u in range(s + 1):
                if u + 1 >= hold and all(phases[v] == phases[u] for v in range(u - hold + 1, u + 1)):
                    best = max(best, ranks.get(phases[u], progress.UNSEEN_RANK))
            if ranks.get(phases[s], progress.UNSEEN_RANK) < best:
                count += 1
            else:
                break
        out.append(count)
    return out


def episode(phases, p_fail, onset=None, instruction=TASK, episode_id=""):
    steps = len(phases)
    index = np.array([PHASE_TO_INDEX[name] for name in phases], np.int64)
    true_fail = np.zeros(steps, np.int64) if onset is None else (np.arange(steps) >= onset).astype(np.int64)
    return metrics.EpisodePredictions(index, index, np.asarray(p_fail, float), true_fail, np.zeros(steps),
                                      np.zeros(steps, np.int64), np.ones(steps, bool), onset is None, episode_id,
                                      instruction)


def test_regression_runs_match_a_plain_loop():
    rng = np.random.default_rng(0)
    names = ["reach", "pick", "transport", "place", "push"]   # "push" is not in RANKS: unseen, ranks lowest
    for trial in range(40):
        phases = list(rng.choice(names, size=int(rng.integers(1, 25)), p=[0.3, 0.25, 0.2, 0.15, 0.1]))
        hold = int(rng.integers(1, 4))
        got = progress.regression_runs([PHASE_TO_INDEX[name] for name in phases], RANKS, hold)
        assert got.tolist() == loop_runs(phases, RANKS, hold), (phases, hold)


def test_progress_state_by_hand_flicker_rebase_and_bad_phase():
    state = progress.ProgressState(RANKS)            # hold 2: a phase counts once seen twice in a row
    sequence = ["reach", "reach", "pick", "reach", "pick", "pick", "reach", "reach", "reach"]
    # pick once then reach: pick was never held, so no regression; pick held (t=5), then reach 3 steps.
    assert [state.update(p) for p in sequence] == [0, 0, 0, 0, 0, 0, 1, 2, 3]
    state.rebase()                                   # a recovery resumed at reach: the bar drops
    assert [state.update(p) for p in ["reach", "pick", "reach"]] == [0, 0, 0]
    state.reset()
    assert state.update("transport") == 0
    with pytest.raises(ValueError, match="unknown phase 'grasp'"):
        state.update("grasp")
    with pytest.raises(ValueError, match="hold_steps must be an integer >= 1"):
        progress.ProgressState(RANKS, 0)


def test_phase_ranks_come_from_the_nominal_labelled_steps():
    nominal = episode(["reach"] * 2 + ["pick"] * 4 + ["transport"] * 2, np.zeros(8))
    # Failure at step 3: only reach (t=0) and pick (t=1) are before the onset; transport is not.
    failed = episode(["reach", "pick", "pick", "transport", "reach"], np.zeros(5), onset=3)
    other = episode(["reach", "push", "push"], np.zeros(3), instruction="push the puck")
    ranks = progress.phase_ranks([nominal, failed, other])
    assert ranks == {TASK: {"pick": pytest.approx((2 / 8 + 1 / 3) / 2), "reach": 0.0, "transport": 6 / 8},
                     "push the puck": {"push": pytest.approx(1 / 3), "reach": 0.0}}
    with pytest.raises(ValueError, match="episode 'x' has no instruction"):
        progress.phase_ranks([episode(["reach"], [0.0], instruction="", episode_id="x")])


def drop_validation_set(rng, nominal=12, failures=6):
    """Nominal runs go reach -> pick -> transport -> place with p_fail noise and one spike each;
    a failure drops the puck after transport: the phase goes back to reach while p_fail stays
    at the nominal level (the p_fail rule cannot see it without false alarms)."""
    episodes = []
    for i in range(nominal):
        phases = ["reach"] * 5 + ["pick"] * 5 + ["transport"] * 5 + ["place"] * 5
        p_fail = rng.uniform(0.0, 0.3, 20)
        p_fail[rng.integers(20)] = rng.uniform(0.5, 0.9)
        episodes.append(episode(phases, p_fail, episode_id=f"nominal{i}"))
    for i in range(failures):
        phases = ["reach"] * 5 + ["pick"] * 5 + ["transport"] * 4 + ["reach"] * 6
        episodes.append(episode(phases, rng.uniform(0.0, 0.3, 20), onset=14, episode_id=f"drop{i}"))
    return episodes


def test_calibrate_adds_the_progress_alarm_where_it_catches_what_p_fail_misses():
    episodes = drop_validation_set(np.random.default_rng(1))
    ranks = progress.phase_ranks(episodes)
    alone = calibration.calibrate(episodes)
    assert alone["validation"]["failure_detection_recall"] == 0.0 and "progress" not in alone
    point = calibration.calibrate(episodes, phase_ranks=ranks)
    # Every drop caught once the phase has been back for regress_steps steps: 2, 3, 4 and 6 catch
    # all six (8 of the 6 steps back is too many), and the soonest wins (delay m - 1).
    assert point["progress"] == {"regress_steps": 2, "hold_steps": progress.HOLD_STEPS, "phase_ranks": ranks}
    assert point["validation"]["failure_detection_recall"] == 100.0
    assert point["validation"]["failure_detection_delay"] == 1.0
    assert point["validation"]["false_alarms_per_nominal_episode"] == 0.0
    assert len(point["candidates"]) == len(calibration.DEFAULT_GRID) * (1 + len(calibration.DEFAULT_REGRESS_GRID))
    assert point["conformal_bound_over_grid"] == min(1.0, len(point["candidates"]) * point["conformal_bound"])
    # The chosen rule, applied: the same metrics as the calibration reports.
    alarms = [calibration.episode_alarms(e, point) for e in episodes]
    detection = metrics.failure_detection(episodes, alarms)
    assert detection["failure_detection_recall"] == 100.0 and detection["false_alarms_per_nominal_episode"] == 0.0
    with pytest.raises(ValueError, match="phase_ranks lack the instructions"):
        calibration.calibrate(episodes, phase_ranks={"another task": RANKS})


def test_a_progress_alarm_that_fires_on_nominal_runs_is_never_chosen():
    rng = np.random.default_rng(2)
    episodes = drop_validation_set(rng)
    # Every nominal run now goes back for 8 steps (a long re-grasp): no regress_steps <= 8 keeps it quiet.
    for i in range(12):
        phases = ["reach"] * 4 + ["pick"] * 4 + ["reach"] * 8 + ["pick"] * 4
        episodes[i] = episode(phases, episodes[i].p_fail, episode_id=f"nominal{i}")
    point = calibration.calibrate(episodes, phase_ranks=progress.phase_ranks(episodes))
    assert "progress" not in point
    progress_candidates = [c for c in point["candidates"] if c["regress_steps"] is not None]
    assert progress_candidates and not any(c["feasible"] for c in progress_candidates)


def test_alarm_state_streams_episode_alarms_and_rebases():
    rng = np.random.default_rng(3)
    point = {"threshold": 0.8, "k": 2, "n": 3,
             "progress": {"regress_steps": 2, "hold_steps": 2, "phase_ranks": {TASK: RANKS}}}
    for trial in range(20):
        steps = int(rng.integers(1, 30))
        phases = list(rng.choice(["reach", "pick", "transport", "place", "push"], size=steps))
        e = episode(phases, rng.uniform(0, 1, steps))
        expected = calibration.episode_alarms(e, point)
        state = calibration.AlarmState(point, instruction=TASK)
        assert [state.update(p, name) for p, name in zip(e.p_fail, phases)] == expected.tolist()
        p_fail_only = calibration.alarm_sequence(e.p_fail, point)
        assert np.all(expected >= p_fail_only)
    state = calibration.AlarmState(point)
    with pytest.raises(ValueError, match=r"call reset\(instruction\) first"):
        state.update(0.1, "reach")
    state.reset(TASK)
    with pytest.raises(ValueError, match="needs the predicted phase"):
        state.update(0.1)
    with pytest.raises(ValueError, match="needs the episode's instruction"):
        calibration.episode_alarms(episode(["reach"], [0.1], instruction=""), point)


def test_an_instruction_without_a_phase_order_falls_back_to_p_fail(caplog):
    point = {"threshold": 0.5, "k": 1, "n": 1,
             "progress": {"regress_steps": 1, "hold_steps": 1, "phase_ranks": {TASK: RANKS}}}
    e = episode(["pick", "reach", "reach"], [0.1, 0.1, 0.9], instruction="open the drawer")
    calibration._warn_no_phase_order.cache_clear()
    with caplog.at_level(logging.WARNING):
        assert calibration.episode_alarms(e, point).tolist() == [False, False, True]
    assert "no phase order for the instruction 'open the drawer'" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):   # once per instruction and point, not at every episode
        assert calibration.episode_alarms(e, point).tolist() == [False, False, True]
    assert "no phase order" not in caplog.text
    assert calibration.episode_alarms(episode(["pick", "reach", "reach"], [0.1, 0.1, 0.9]), point).tolist() == [
        False, True, True]


@pytest.mark.parametrize("progress_section,message", [
    ({"regress_steps": 2, "hold_steps": 2}, r"progress must hold \['regress_steps', 'hold_steps', 'phase_ranks'\]"),
    ({"regress_steps": 0, "hold_steps": 2, "phase_ranks": {TASK: RANKS}}, "progress.regress_steps must be an integer"),
    ({"regress_steps": 2, "hold_steps": 2, "phase_ranks": {TASK: {"grasp": 0.1}}}, "unknown phase 'grasp'"),
    ({"regress_steps": 2, "hold_steps": 2, "phase_ranks": {TASK: {"pick": float("nan")}}}, "must be a finite number"),
    ({"regress_steps": 2, "hold_steps": 2, "phase_ranks": {}}, "must map instructions"),
])
def test_check_operating_point_names_a_malformed_progress_section(progress_section, message):
    with pytest.raises(ValueError, match="bundle point: .*" + message):
        calibration.check_operating_point({"threshold": 0.5, "k": 1, "n": 1, "progress": progress_section},
                                          "bundle point")


def test_streaming_alarm_is_episode_alarms_over_its_own_outputs(tmp_path):
    """A bundle whose point has a progress alarm: the streaming ``alarm`` at every step equals
    the offline rule over the phases and p_fail the monitor returned (p_fail never reaches the
    threshold here, so every alarm is the progress part)."""
    tiny = tiny_monitor()
    rng = np.random.default_rng(4)
    ranks = {name: float(rank) for name, rank in zip(PHASES, rng.permutation(len(PHASES)))}
    point = {"threshold": 1.0000001, "k": 1, "n": 1, "chosen_on": "validation",
             "progress": {"regress_steps": 1, "hold_steps": 1, "phase_ranks": {"pick up the block": ranks}}}
    bundle = load_bundle(export_tiny_bundle(str(tmp_path / "bundle"), tiny, operating_point=point))
    monitor = StreamingMonitor(bundle, warm_up=False)
    monitor.reset("pick up the block")
    frames = rng.integers(0, 256, (12, *bundle.image_hw, 3), dtype=np.uint8)
    outputs = [monitor.step({camera: frames[t] for camera in bundle.cameras}) for t in range(12)]
    phases = [out["phase"] for out in outputs]
    e = episode(phases, [out["p_fail"] for out in outputs], instruction="pick up the block")
    alarms = [out["alarm"] for out in outputs]
    assert alarms == calibration.episode_alarms(e, point).tolist()
    assert 0 < sum(alarms) < len(alarms)   # the phases these seeds give do go back, and forward again


def test_compare_alarms_script_reads_a_calibrated_and_evaluated_run(tmp_path):
    """scripts/compare_alarms.py: the chosen point (with progress), the one without stillness and
    the p_fail rule alone, each scored on the run's eval/predictions.csv (the instruction column
    round-trips)."""
    import json
    import os
    import subprocess
    import sys

    from rmjax.evaluation import report, runner

    episodes = drop_validation_set(np.random.default_rng(5))
    point = calibration.calibrate(episodes, phase_ranks=progress.phase_ranks(episodes))
    run = tmp_path / "qwen_temporal_b13_s0"
    (run / "eval").mkdir(parents=True)
    (run / "operating_point.json").write_text(json.dumps(point))
    results = [runner.EpisodeResult(e.episode_id, e.instruction, e, np.eye(len(PHASES))[e.pred_phase], {})
               for e in episodes]
    report.write_predictions_csv(str(run / "eval" / report.PREDICTIONS_FILE), results)
    assert [e.instruction for e in report.read_predictions_csv(run / "eval" / report.PREDICTIONS_FILE)] == [TASK] * 18
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run([sys.executable, "scripts/compare_alarms.py", str(run)], cwd=repo, capture_output=True,
                          text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert done.returncode == 0, done.stderr
    row = done.stdout.splitlines()[2]
    assert row.startswith(f"| `qwen_temporal_b13_s0` | {calibration.describe_alarm(point)} | 100.0 % at 0.00 FA")
    assert "or the predicted phase back below the one reached for 2 steps in a row" in row
    cells = row.split(" | ")
    assert cells[3:5] == cells[1:3]             # no stillness candidate (no frame changes): (b) is (a)
    alone = calibration.calibrate(episodes)["validation"]    # what --nophase_progress chooses, scored here
    assert cells[6].startswith(f"{alone['failure_detection_recall']:.1f} % at "
                               f"{alone['false_alarms_per_nominal_episode']:.2f} FA")
    assert alone["failure_detection_recall"] < 100.0
