"""The stillness alarm (``rmjax.evaluation.motion``) and its place in the calibrated rule.

The frame change is checked by hand on tiny frames (exact: a mean of integers), the still count
against a loop written from the module docstring; the calibration on synthetic validation sets
where the answer is known: stalls whose p_fail looks nominal are caught only with the stillness
alarm, and one that fires on a nominal pause is never chosen. The frame changes travel from the
evaluation pass (``runner.collect_episodes``) into predictions.csv and back, and the streaming
monitor's ``alarm`` is the offline ``episode_alarms`` over its own outputs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rmjax import metrics
from rmjax.evaluation import calibration, motion, offline, report, runner
from rmjax.serve import StreamingMonitor
from rmjax.serve.streaming import FrameError
from rmjax.serve.bundle import load_bundle
from tiny_monitor import export_tiny_bundle, tiny_monitor


def loop_runs(change, tolerance):
    """At t: the steps s <= t, counted back from t, with change[s] <= tolerance until one is not."""
    out = []
    for t in range(len(change)):
        count = 0
        while count <= t and change[t - count] <= tolerance:
            count += 1
        out.append(count)
    return out


def episode(change, p_fail, onset=None, episode_id=""):
    steps = len(change)
    zeros = np.zeros(steps, np.int64)
    true_fail = zeros if onset is None else (np.arange(steps) >= onset).astype(np.int64)
    return metrics.EpisodePredictions(zeros, zeros, np.asarray(p_fail, float), true_fail, np.zeros(steps), zeros,
                                      np.ones(steps, bool), onset is None, episode_id,
                                      frame_change=np.asarray(change, float))


def test_frame_change_by_hand():
    a = np.zeros((2, 2, 2, 3), np.uint8)
    b = a.copy()
    b[0, 0, 0] = (255, 0, 3)       # 258 levels over 24 values (uint8 must not wrap: 0 - 255 is 255)
    assert motion.frame_change(None, a) == math.inf
    assert motion.frame_change(a, b) == motion.frame_change(b, a) == 258 / 24
    assert motion.frame_change(a, a) == 0.0
    with pytest.raises(ValueError, match=r"frames of shapes \(2, 2, 2, 3\) and \(1, 2, 2, 3\)"):
        motion.frame_change(a, a[:1])


def test_still_runs_match_a_plain_loop_and_the_step_count():
    rng = np.random.default_rng(0)
    for trial in range(40):
        change = rng.choice([0.0, 0.3, 0.5, 0.9, 3.0], size=int(rng.integers(1, 30)))
        change[0] = math.inf
        for tolerance in (0.0, 0.5, 1.0):
            runs = motion.still_runs(change, tolerance)
            assert runs.tolist() == loop_runs(change, tolerance)
            count = motion.StillCount(tolerance)
            assert [count.update(None if t == 0 else value) for t, value in enumerate(change)] == runs.tolist()
    with pytest.raises(ValueError, match="no NaN"):
        motion.still_runs([math.inf, float("nan")])
    with pytest.raises(ValueError, match=r"must be 1-D \[T\]"):
        motion.still_runs(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="a change must be >= 0"):
        motion.StillCount().update(-1.0)
    with pytest.raises(ValueError, match="tolerance must be a finite number"):
        motion.StillCount(math.inf)


def stall_validation_set(rng):
    """12 nominal episodes (moving frames, one 2-step pause each; p_fail noise up to 0.3) and 6
    stalls whose frames stop changing from step 10 while p_fail stays lower than the nominal
    runs' (the p_fail rule cannot see them without false alarms)."""
    episodes = []
    for i in range(12):
        change = np.r_[math.inf, rng.uniform(2.0, 6.0, 19)]
        change[5 + i % 6:7 + i % 6] = 0.1
        p_fail = rng.uniform(0.0, 0.2, 20)
        p_fail[10:14] = 0.3
        episodes.append(episode(change, p_fail, episode_id=f"nominal{i}"))
    for i in range(6):
        change = np.r_[math.inf, rng.uniform(2.0, 6.0, 9), rng.uniform(0.0, 0.4, 10)]
        episodes.append(episode(change, rng.uniform(0.0, 0.2, 20), onset=10, episode_id=f"stall{i}"))
    return episodes


def test_calibrate_adds_the_stillness_alarm_where_it_catches_what_p_fail_misses():
    episodes = stall_validation_set(np.random.default_rng(1))
    alone = calibration.calibrate(episodes, still_grid=())
    assert alone["validation"]["failure_detection_recall"] == 0.0 and "stillness" not in alone
    point = calibration.calibrate(episodes)
    # Nominal pauses last 2 steps, so still_steps 3 is the soonest feasible: every stall caught at
    # its third still step (delay 2); both tolerances catch them, the smaller one is preferred.
    assert point["stillness"] == {"still_steps": 3, "tolerance": 0.5}
    assert point["validation"]["failure_detection_recall"] == 100.0
    assert point["validation"]["failure_detection_delay"] == 2.0
    assert point["validation"]["false_alarms_per_nominal_episode"] == 0.0
    assert len(point["candidates"]) == len(calibration.DEFAULT_GRID) * (1 + len(calibration.DEFAULT_STILL_GRID))
    alarms = [calibration.episode_alarms(e, point) for e in episodes]
    assert metrics.failure_detection(episodes, alarms)["failure_detection_recall"] == 100.0
    assert "or the frames changing by <= 0.5 levels for 3 steps in a row" in calibration.summary(point)
    # Episodes without frame changes: no stillness option at all (and no error).
    bare = [metrics.EpisodePredictions(**{**vars(e), "frame_change": None}) for e in episodes]
    assert "stillness" not in calibration.calibrate(bare)
    with pytest.raises(ValueError, match="needs the episode's frame changes"):
        calibration.episode_alarms(bare[0], point)


def test_a_stillness_alarm_that_fires_on_nominal_pauses_is_never_chosen():
    episodes = stall_validation_set(np.random.default_rng(2))
    for i in range(12):  # every nominal run now pauses for 9 steps (longer than any still_steps)
        change = episodes[i].frame_change.copy()
        change[5:14] = 0.0
        episodes[i] = episode(change, episodes[i].p_fail, episode_id=f"nominal{i}")
    point = calibration.calibrate(episodes)
    assert "stillness" not in point
    still = [c for c in point["candidates"] if c["still_steps"] is not None]
    assert still and not any(c["feasible"] for c in still)


def test_alarm_state_streams_episode_alarms_with_stillness():
    rng = np.random.default_rng(3)
    point = {"threshold": 0.8, "k": 2, "n": 3, "stillness": {"still_steps": 3, "tolerance": 0.5}}
    for trial in range(20):
        steps = int(rng.integers(1, 30))
        change = np.r_[math.inf, rng.choice([0.0, 0.4, 2.0], size=steps - 1)]
        e = episode(change, rng.uniform(0, 1, steps))
        expected = calibration.episode_alarms(e, point)
        state = calibration.AlarmState(point)
        assert [state.update(p, None, None if t == 0 else c)
                for t, (p, c) in enumerate(zip(e.p_fail, change))] == expected.tolist()
    for section, message in [({"still_steps": 3}, r"stillness must hold \['still_steps', 'tolerance'\]"),
                             ({"still_steps": 0, "tolerance": 0.5}, "still_steps must be an integer >= 1"),
                             ({"still_steps": 3, "tolerance": -1}, "tolerance must be a finite number >= 0")]:
        with pytest.raises(ValueError, match="bundle point: .*" + message):
            calibration.check_operating_point({"threshold": 0.5, "k": 1, "n": 1, "stillness": section},
                                              "bundle point")


def test_frame_changes_come_from_the_eval_windows_and_round_trip_through_the_csv(tmp_path):
    """collect_episodes: the change at t is that of frames t - 1 and t of the window ending at t
    (inf at t = 0, where the window holds copies of frame 0); predictions.csv keeps it."""
    rng = np.random.default_rng(4)
    steps, window, span = 5, 3, 4                              # H = 3, H + D = 4
    frames = rng.integers(0, 256, (steps, 2, 4, 4, 3), dtype=np.uint8)
    frames[3] = frames[2]                                      # a still step
    times = [[max(t - span + 1 + i, 0) for i in range(span)] for t in range(steps)]
    batch = {"frames": frames[np.asarray(times)], "timestep": np.asarray([[max(t - window + 1 + i, 0)
                                                                          for i in range(window)] for t in range(steps)]),
             "episode_id": np.asarray([b"e0"] * steps), "valid": np.ones(steps, bool),
             "instruction": np.asarray([b"task"] * steps)}
    batch.update({key: np.zeros((steps, window), np.int64) for key in ("phase", "failure", "completion")})
    batch["label_mask"] = np.ones((steps, window), bool)
    commands = np.r_[math.inf, rng.uniform(0, 1, steps - 1)].astype(np.float32)   # the final readout's at t
    batch["arm_command"] = np.stack([np.r_[np.zeros(window - 1, np.float32), commands[t]] for t in range(steps)])
    outputs = {"phase_probs": np.full((steps, window, 7), 1 / 7), "p_fail": np.zeros((steps, window)),
               "p_comp": np.zeros((steps, window))}
    (result,) = runner.collect_episodes([batch], lambda b: outputs, progress=False)
    expected = [math.inf] + [motion.frame_change(frames[t - 1], frames[t]) for t in range(1, steps)]
    np.testing.assert_allclose(result.predictions.frame_change, expected, rtol=0, atol=0)
    assert result.predictions.frame_change[3] == 0.0
    np.testing.assert_array_equal(result.predictions.arm_command, commands)
    path = report.write_predictions_csv(tmp_path / "predictions.csv", [result])
    (back,) = report.read_predictions_csv(path)
    np.testing.assert_array_equal(back.frame_change, expected)   # written exactly (repr)
    np.testing.assert_array_equal(back.arm_command, commands)
    # Files of before the columns: no arm commands; neither those nor frame changes.
    lines = open(path).read().splitlines()
    for cut, names in ((1, ("arm_command",)), (2, ("arm_command", "frame_change"))):
        (tmp_path / "old.csv").write_text("\n".join(line.rsplit(",", cut)[0] for line in lines) + "\n")
        (old,) = report.read_predictions_csv(tmp_path / "old.csv")
        assert {name for name in ("frame_change", "arm_command") if getattr(old, name) is None} == set(names)
    del batch["arm_command"]                                    # batches without it: none in the episode
    (result,) = runner.collect_episodes([batch], lambda b: outputs, progress=False)
    assert result.predictions.arm_command is None


def test_streaming_alarm_with_stillness_fires_on_repeated_frames(tmp_path):
    """A bundle whose point has a stillness alarm (p_fail never reaches its threshold): the
    streaming ``alarm`` is the offline rule over the monitor's own frame changes, and fires from
    the third repeat of a frame."""
    tiny = tiny_monitor()
    rng = np.random.default_rng(5)
    point = {"threshold": 1.0000001, "k": 1, "n": 1, "chosen_on": "validation",
             "stillness": {"still_steps": 3, "tolerance": 0.5}}
    bundle = load_bundle(export_tiny_bundle(str(tmp_path / "bundle"), tiny, operating_point=point))
    monitor = StreamingMonitor(bundle, warm_up=False)
    monitor.reset("pick up the block")
    frames = rng.integers(0, 256, (10, *bundle.image_hw, 3), dtype=np.uint8)
    frames[4:8] = frames[3]                                    # frames 3..7 the same: still at 4, 5, 6, 7
    outputs = [monitor.step({camera: frames[t] for camera in bundle.cameras}) for t in range(10)]
    changes = [out["frame_change"] for out in outputs]
    assert changes[0] is None and changes[4:8] == [0.0] * 4 and min(changes[1:4] + changes[8:]) > 10
    e = episode([math.inf] + changes[1:], [out["p_fail"] for out in outputs])
    alarms = [out["alarm"] for out in outputs]
    assert alarms == calibration.episode_alarms(e, point).tolist()
    assert alarms == [False] * 6 + [True, True, False, False]
    monitor.reset("pick up the block")                          # a new episode forgets the last frame
    assert monitor.step({camera: frames[7] for camera in bundle.cameras})["frame_change"] is None


def test_a_motion_gated_point_is_checked_and_the_streaming_alarm_applies_its_gate(tmp_path):
    """``stillness.min_command`` is validated with the point and goes into the bundle; the streaming
    ``alarm`` applies it where ``step`` is given the arm's command behind the frames (the offline
    ``episode_alarms`` over an episode with that ``arm_command``), and counts every still frame
    without it."""
    point = {"threshold": 1.0000001, "k": 1, "n": 1, "stillness": {"still_steps": 3, "tolerance": 1.0, "min_command": 0.2}}
    assert calibration.stillness_rule(point) == {"still_steps": 3, "tolerance": 1.0, "min_command": 0.2}
    with pytest.raises(ValueError, match=r"stillness.min_command must be a finite number >= 0, got -1"):
        calibration.check_operating_point({**point, "stillness": {**point["stillness"], "min_command": -1}})
    bundle = load_bundle(export_tiny_bundle(str(tmp_path / "bundle"), tiny_monitor(), operating_point=point))
    assert bundle.operating_point == point
    monitor = StreamingMonitor(bundle, warm_up=False)
    frames = np.random.default_rng(6).integers(0, 256, (9, *bundle.image_hw, 3), dtype=np.uint8)
    frames[2:9] = frames[1]                                    # still from step 2 on
    commands = [math.inf, 1.0, 1.0, 0.0, 0.0, 0.5, 0.5, 0.5, 0.1]   # a grasp closing at 3-4 and 8: not asked to move
    runs = {}
    for name, given in (("gated", commands), ("ungated", [None] * 9)):
        monitor.reset("pick up the block")
        outputs = [monitor.step({camera: frames[t] for camera in bundle.cameras}, arm_command)
                   for t, arm_command in enumerate(given)]
        runs[name] = [out["alarm"] for out in outputs]
        changes = [math.inf] + [out["frame_change"] for out in outputs[1:]]
    e = episode(changes, [0.0] * 9)
    assert runs["ungated"] == calibration.episode_alarms(e, point).tolist() == [False] * 4 + [True] * 5
    gated = metrics.EpisodePredictions(**{**vars(e), "arm_command": np.asarray(commands)})
    assert runs["gated"] == calibration.episode_alarms(gated, point).tolist() == [False] * 7 + [True, False]
    with pytest.raises(FrameError, match="arm_command must be a number >= 0"):
        monitor.step({camera: frames[0] for camera in bundle.cameras}, -1.0)


def test_the_motion_gate_withholds_frames_the_arm_was_not_asked_to_move_in():
    """``motion.gate`` against a loop: +inf where there was no command behind the frame (0) or one
    below the gate."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        steps = int(rng.integers(1, 20))
        change = np.r_[math.inf, rng.choice([0.0, 0.3, 2.0], size=steps - 1)]
        command = np.r_[math.inf, rng.choice([0.0, 0.05, 0.2, 1.0], size=steps - 1)]
        for min_command in (0.0, 0.1, 0.3):
            expected = [math.inf if command[t] == 0 or command[t] < min_command else change[t] for t in range(steps)]
            assert motion.gate(change, command, min_command).tolist() == expected
    with pytest.raises(ValueError, match=r"arm_command \(2,\) and change \(3,\)"):
        motion.gate([math.inf, 0, 0], [math.inf, 0], 0.1)


def test_offline_calibration_chooses_the_motion_gate_that_keeps_grasp_pauses_out():
    """Nominal runs hold still for 4 steps while the gripper closes (no arm command) or a
    controller converges (commands of 0.05); stalls hold still while the arm is commanded:
    without the arm's commands the stillness alarm must wait longer than the pauses (6 steps),
    and so it must with the commands at gate 0 (which withholds the grasps only); gate 0.1
    withholds both pauses and lets it fire at the stall's third still step. The point records
    the gate, and the alarms equal ``episode_alarms`` on the episodes with their commands."""
    rng = np.random.default_rng(8)
    episodes = []
    for i in range(24):
        steps, stall = 30, i >= 16
        change = np.r_[math.inf, rng.uniform(2, 6, steps - 1)]
        command = np.r_[math.inf, rng.uniform(0.4, 1.0, steps - 1)]
        if stall:
            change[12:] = 0.0                                    # jammed from 12 on, the arm still commanded
        else:
            change[10:14], command[10:14] = 0.0, 0.05 * (i % 2)   # a grasp (no command) or a converged controller
        base = episode(change, rng.uniform(0.0, 0.3, steps), 12 if stall else None, f"e{i}")
        episodes.append(metrics.EpisodePredictions(**{**vars(base), "arm_command": command}))
    without = offline.choose_operating_point([metrics.EpisodePredictions(**{**vars(e), "arm_command": None})
                                              for e in episodes], phase_progress=False)
    assert "motion_gates" not in without and without["stillness"]["still_steps"] == 6
    point = offline.choose_operating_point(episodes, phase_progress=False)
    assert point["stillness"] == {"still_steps": 3, "tolerance": 0.5, "min_command": 0.1}
    assert [gate["min_command"] for gate in point["motion_gates"]] == list(calibration.DEFAULT_COMMAND_GRID)
    assert point["motion_gates"][0]["stillness"]["still_steps"] == 6     # gate 0: the converged pauses count
    assert point["validation"]["failure_detection_delay"] == 2.0 < without["validation"]["failure_detection_delay"]
    alarms = [calibration.episode_alarms(e, point) for e in episodes]
    assert metrics.failure_detection(episodes, alarms)["failure_detection_recall"] == 100.0
    assert metrics.failure_detection(episodes, alarms)["false_alarms_per_nominal_episode"] == 0.0
    with pytest.raises(ValueError, match="carry no arm_command"):
        calibration.check_gate_inputs([metrics.EpisodePredictions(**{**vars(episodes[0]), "arm_command": None})],
                                      point, "rescore")


def test_compare_alarms_script_scores_the_point_with_and_without_stillness(tmp_path):
    import json
    import os
    import subprocess
    import sys

    episodes = stall_validation_set(np.random.default_rng(6))
    point = calibration.calibrate(episodes)
    assert "stillness" in point
    run = tmp_path / "qwen_temporal_b25_s1"
    (run / "eval").mkdir(parents=True)
    (run / "operating_point.json").write_text(json.dumps(point))
    results = [runner.EpisodeResult(e.episode_id, "", e, np.eye(7)[e.pred_phase], {}) for e in episodes]
    report.write_predictions_csv(str(run / "eval" / report.PREDICTIONS_FILE), results)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run([sys.executable, "scripts/compare_alarms.py", str(run)], cwd=repo, capture_output=True,
                          text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert done.returncode == 0, done.stderr
    cells = done.stdout.splitlines()[2].split(" | ")
    assert cells[1] == calibration.describe_alarm(point) and cells[2].startswith("100.0 % at 0.00 FA, delay 2.0")
    without = calibration.calibrate(episodes, still_grid=())      # what --nostillness chooses
    assert cells[3] == calibration.describe_alarm(without) == cells[5]
    assert cells[4].startswith(f"{without['validation']['failure_detection_recall']:.1f} % at ")


def test_alarm_state_names_the_parts_and_the_orchestrator_records_them():
    from rmjax.orchestrator import graph as graph_lib
    from rmjax.orchestrator.graph import Node, Prediction, TaskGraph

    point = {"threshold": 0.5, "k": 1, "n": 1, "stillness": {"still_steps": 2, "tolerance": 0.5}}
    state = calibration.AlarmState(point)
    answers = [(state.update(p, None, c), state.parts) for p, c in [(0.1, None), (0.9, 0.0), (0.9, 0.0), (0.1, 0.0),
                                                                    (0.1, 3.0)]]
    assert answers == [(False, ()), (True, ("p_fail",)), (True, ("p_fail", "stillness")), (True, ("stillness",)),
                       (False, ())]
    graph = TaskGraph("push", (Node("reach", "reach", "back_off"), Node("push", "push", "back_off")))
    orchestrator = graph_lib.Orchestrator(graph, calibration.AlarmState(point))
    for step, change in enumerate([None, 3.0, 0.2, 0.1]):      # still from step 2: the alarm at step 3
        orchestrator.update(step, Prediction("reach", 0.1, 0.0, frame_change=change), False)
    (alarm,) = [event for event in orchestrator.events if event.kind == "alarm"]
    assert alarm.step == 3 and alarm.detail == "stillness: p_fail 0.10, phase 'reach', frame change 0.10 at reach"
