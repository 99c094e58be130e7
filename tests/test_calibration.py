"""The k-of-n alarm rule and its calibration (``rmjax.evaluation.calibration``) against plain loops.

Every function is compared with a loop written from its docstring (exact: the loops use the
same float64 comparisons, so the tolerance is 0), plus properties: k = n = 1 is the plain
threshold, alarms shrink as the threshold rises, and the split-conformal bound holds on
synthetic exchangeable nominal episodes (a bounded count of false alarms over many draws).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest

from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from rmjax import metrics, runs
from rmjax.data import schema
from rmjax.data.config import DataConfig
from rmjax.evaluation import calibration, offline, report
from rmjax.serve import StreamingMonitor
from rmjax.serve.bundle import BundleError, load_bundle
from tiny_monitor import export_tiny_bundle, tiny_monitor

GRID = calibration.DEFAULT_GRID


# ----------------------------------------------------------------------------- plain-loop references


def loop_alarms(p_fail, threshold, k, n):
    """At t: count the steps of p_fail[max(0, t-n+1) : t+1] at or above the threshold; alarm if >= k."""
    out = []
    for t in range(len(p_fail)):
        count = 0
        for s in range(max(0, t - n + 1), t + 1):
            if p_fail[s] >= threshold:
                count += 1
        out.append(count >= k)
    return np.array(out, bool)


def loop_scores(p_fail, k, n):
    out = []
    for t in range(len(p_fail)):
        window = sorted(p_fail[max(0, t - n + 1): t + 1], reverse=True)
        out.append(window[k - 1] if len(window) >= k else -math.inf)
    return np.array(out)


def loop_detection(episodes, alarms):
    """(recall %, mean delay, false alarms per nominal episode) by walking each episode."""
    detected, delays, failures, rising, nominal = 0, [], 0, 0, 0
    for e, alarm in zip(episodes, alarms):
        if e.is_nominal:
            nominal += 1
            rising += sum(1 for t in range(len(alarm)) if alarm[t] and (t == 0 or not alarm[t - 1]))
        onset = next((t for t in range(len(alarm)) if e.label_mask[t] and e.true_fail[t] == 1), None)
        if onset is None:
            continue
        failures += 1
        hit = next((t for t in range(onset, len(alarm)) if alarm[t]), None)
        if hit is not None:
            detected += 1
            delays.append(hit - onset)
    recall = 100.0 * detected / failures if failures else math.nan
    delay = sum(delays) / len(delays) if delays else math.nan
    return recall, delay, rising / nominal


def loop_threshold(episodes, k, n, target):
    """The lowest threshold, among 'just above a nominal episode's largest score', whose
    index is at least ceil((m+1)(1-target)) and whose false alarms are within the target."""
    maxima = sorted(max(loop_scores(e.p_fail, k, n)) for e in episodes if e.is_nominal)
    m = len(maxima)
    j = 1
    while j / (m + 1) < 1 - target - 1e-12:
        j += 1
    j = min(j, m)
    for value in maxima[j - 1:]:
        threshold = max(float(np.nextafter(value, math.inf)), 0.0)
        alarms = [loop_alarms(e.p_fail, threshold, k, n) for e in episodes]
        if loop_detection(episodes, alarms)[2] <= target:
            return threshold, (m + 1 - j) / (m + 1)
    raise AssertionError("unreachable: above every nominal score there is no false alarm")


def loop_calibrate(episodes, target, grid, held_out=None):
    """Every (k, n)'s threshold on ``held_out``'s nominal episodes (default: ``episodes``'), the
    best recall on ``episodes`` among those within the budget there."""
    best = None
    for k, n in grid:
        threshold, bound = loop_threshold(episodes if held_out is None else held_out, k, n, target)
        recall, delay, false_alarms = loop_detection(episodes, [loop_alarms(e.p_fail, threshold, k, n)
                                                                for e in episodes])
        key = (false_alarms > target, -(0 if math.isnan(recall) else recall), math.inf if math.isnan(delay) else delay,
               false_alarms, n, k)
        if best is None or key < best[0]:
            best = (key, {"threshold": threshold, "k": k, "n": n, "conformal_bound": bound})
    return best[1]


# ----------------------------------------------------------------------------- synthetic episodes


def episode(p_fail, onset=None, episode_id=""):
    """A labelled episode; failure from ``onset`` (None: nominal)."""
    p_fail = np.asarray(p_fail, np.float64)
    steps = p_fail.size
    true_fail = np.zeros(steps, np.int64) if onset is None else (np.arange(steps) >= onset).astype(np.int64)
    return metrics.EpisodePredictions(true_phase=np.zeros(steps, np.int64), pred_phase=np.zeros(steps, np.int64),
                                      p_fail=p_fail, true_fail=true_fail, p_comp=np.zeros(steps),
                                      true_comp=np.zeros(steps, np.int64), label_mask=np.ones(steps, bool),
                                      is_nominal=onset is None, episode_id=episode_id)


def test_detection_of_given_alarms_by_hand():
    """Alarms per episode (as from different points): recall over the failure episodes, delay
    over the detected ones, false alarms as rising edges per nominal episode; no detection:
    delay None (JSON), not NaN."""
    episodes = [episode([0.0] * 6, onset=2), episode([0.0] * 6, onset=3), episode([0.0] * 6), episode([0.0] * 6)]
    alarms = [np.array([0, 0, 0, 1, 1, 0], bool), np.zeros(6, bool),                 # delay 1; missed
              np.array([1, 0, 1, 1, 0, 0], bool), np.zeros(6, bool)]                 # two rising edges; none
    assert calibration.detection_of(episodes, alarms) == {
        "failure_detection_recall": 50.0, "failure_detection_delay": 1.0,
        "false_alarms_per_nominal_episode": 1.0, "false_alarm_episode_rate": 50.0}
    assert calibration.detection_of(episodes[1:2], alarms[1:2])["failure_detection_delay"] is None


def noisy_p_fail(rng, steps, level=0.2, spikes=0, rise_at=None, shape=()):
    """p_fail [*shape, steps] of a smooth-ish monitor: AR(1) noise around ``level``, optional
    one-step spikes, and a sustained rise to ~0.85 from ``rise_at`` (the last two for shape ())."""
    steps_noise = rng.normal(scale=0.08, size=(*shape, steps))
    noise = np.zeros((*shape, steps))
    for t in range(1, steps):
        noise[..., t] = 0.6 * noise[..., t - 1] + steps_noise[..., t]
    p = np.clip(level + noise, 0.0, 1.0)
    for t in rng.choice(steps, size=spikes, replace=False):
        p[..., t] = rng.uniform(0.7, 0.95)
    if rise_at is not None:
        p[rise_at:] = np.clip(0.85 + rng.normal(scale=0.05, size=steps - rise_at), 0.0, 1.0)
    return p


def validation_set(seed, nominal=20, failures=10, spikes=1):
    rng = np.random.default_rng(seed)
    episodes = [episode(noisy_p_fail(rng, int(rng.integers(20, 40)), spikes=spikes), episode_id=f"nom{i}")
                for i in range(nominal)]
    for i in range(failures):
        steps = int(rng.integers(25, 40))
        onset = int(rng.integers(8, steps - 6))
        episodes.append(episode(noisy_p_fail(rng, steps, spikes=spikes, rise_at=onset + int(rng.integers(0, 3))),
                                onset=onset, episode_id=f"fail{i}"))
    return episodes


# ----------------------------------------------------------------------------- the rule


@pytest.mark.parametrize("k,n", [(1, 1), (1, 3), (2, 3), (3, 3), (2, 5), (4, 4)])
def test_alarm_sequence_and_scores_match_plain_loops(k, n):
    rng = np.random.default_rng(k * 10 + n)
    for steps in (1, 2, n, 17):
        p_fail = rng.uniform(size=steps)
        p_fail[rng.integers(steps)] = 0.5  # a value exactly at the threshold counts as above
        np.testing.assert_array_equal(calibration.debounced_scores(p_fail, k, n), loop_scores(p_fail, k, n))
        for threshold in (0.0, 0.3, 0.5, 0.9, 1.0):
            point = {"threshold": threshold, "k": k, "n": n}
            expected = loop_alarms(p_fail, threshold, k, n)
            np.testing.assert_array_equal(calibration.alarm_sequence(p_fail, point), expected)
            state = calibration.AlarmState(point)
            np.testing.assert_array_equal([state.update(p) for p in p_fail], expected)
            state.reset()
            assert [state.update(p) for p in p_fail[:1]] == list(expected[:1])


def test_episode_start_needs_k_steps_and_one_below_keeps_a_k_of_n_alarm():
    point = {"threshold": 0.5, "k": 2, "n": 3}
    # Fewer than n steps at the start: the window is the steps so far; step 0 cannot alarm for k = 2.
    assert calibration.alarm_sequence([0.9, 0.9, 0.1, 0.9, 0.1, 0.1], point).tolist() == [
        False, True, True, True, False, False]
    assert calibration.alarm_sequence([0.9], {"threshold": 0.0, "k": 2, "n": 2}).tolist() == [False]


def test_k_n_1_is_the_plain_threshold_and_the_metrics_default():
    rng = np.random.default_rng(0)
    p_fail = rng.uniform(size=50)
    for threshold in (0.0, 0.25, 0.5, 1.0):
        np.testing.assert_array_equal(calibration.alarm_sequence(p_fail, calibration.AlarmRule(threshold)),
                                      p_fail >= threshold)
    episodes = validation_set(1, nominal=4, failures=3)
    alarms = [calibration.alarm_sequence(e.p_fail, {"threshold": 0.6, "k": 1, "n": 1}) for e in episodes]
    assert metrics.compute_report(episodes, threshold=0.6) == pytest.approx(
        metrics.compute_report(episodes, alarms=alarms), nan_ok=True)


def test_alarms_shrink_as_the_threshold_rises():
    episodes = validation_set(2, nominal=6, failures=6)
    thresholds = np.linspace(0.0, 1.0, 41)
    for k, n in ((1, 1), (2, 3), (3, 4)):
        previous, recalls, alarmed = None, [], []
        for threshold in thresholds:
            alarms = [calibration.alarm_sequence(e.p_fail, {"threshold": threshold, "k": k, "n": n})
                      for e in episodes]
            if previous is not None:
                assert all(np.all(a <= b) for a, b in zip(alarms, previous))  # alarm(t) at a higher threshold implies at a lower
            previous = alarms
            detection = metrics.failure_detection(episodes, alarms, warn=False)
            recalls.append(detection["failure_detection_recall"])
            alarmed.append(detection["false_alarm_episode_rate"])
        assert np.all(np.diff(recalls) <= 0) and np.all(np.diff(alarmed) <= 0)
        assert recalls[0] == 100.0 and recalls[-1] < 100.0


def test_bad_rules_raise_naming_the_field():
    with pytest.raises(ValueError, match="1 <= k <= n"):
        calibration.AlarmRule(0.5, 3, 2)
    with pytest.raises(ValueError, match="threshold must be a finite"):
        calibration.AlarmRule(float("nan"), 1, 1)
    with pytest.raises(ValueError, match=r"operating point: lacks \['n'\]"):
        calibration.alarm_sequence([0.1], {"threshold": 0.5, "k": 1})
    with pytest.raises(ValueError, match="must be integers"):
        calibration.as_rule({"threshold": 0.5, "k": 1.5, "n": 2})
    with pytest.raises(ValueError, match=r"p_fail must be 1-D"):
        calibration.alarm_sequence(np.zeros((2, 2)), calibration.AlarmRule(0.5))
    with pytest.raises(ValueError, match="finite"):
        calibration.AlarmState(calibration.AlarmRule(0.5)).update(float("nan"))


# ----------------------------------------------------------------------------- conformal bound


def test_conformal_index_is_the_finite_sample_quantile():
    for m in (1, 4, 9, 19, 50):
        for alpha in (0.05, 0.1, 0.2, 0.5):
            j = calibration.conformal_index(m, alpha)
            assert j / (m + 1) >= 1 - alpha - 1e-12 and (j == 1 or (j - 1) / (m + 1) < 1 - alpha - 1e-12)
    assert calibration.conformal_index(9, 0.1) == 9 and calibration.conformal_index(8, 0.1) == 9  # 9 > m = 8
    with pytest.raises(ValueError, match="no nominal episode"):
        calibration.conformal_index(0, 0.1)


@pytest.mark.parametrize("k,n", [(1, 1), (2, 3)])
def test_conformal_bound_holds_on_exchangeable_nominal_episodes(k, n):
    """Draw 19 calibration + 1 new nominal episode i.i.d., many times: the new one alarms in at
    most alpha of the draws (up to 3 binomial standard deviations), and not far below
    alpha - 1/(m+1) (the split-conformal lower edge)."""
    alpha, m, trials = 0.1, 19, 600
    rng = np.random.default_rng(7 + k)
    series = noisy_p_fail(rng, 25, shape=(trials, m + 1))
    spiked = rng.random((trials, m + 1)) < 0.5   # half the runs have one spike, i.i.d. over runs
    series[spiked, rng.integers(25, size=spiked.sum())] = rng.uniform(0.7, 0.95, size=spiked.sum())
    alarms = 0
    for trial in series:
        maxima = [calibration.debounced_scores(p, k, n).max() for p in trial[:m]]
        threshold, bound = calibration.conformal_threshold(maxima, alpha)
        assert bound == pytest.approx(0.1)
        alarms += bool(calibration.alarm_sequence(trial[m], {"threshold": threshold, "k": k, "n": n}).any())
    sigma = math.sqrt(alpha * (1 - alpha) / trials)
    assert alarms / trials <= alpha + 3 * sigma, alarms
    assert alarms / trials >= alpha - 1 / (m + 1) - 3 * sigma, alarms


def test_conformal_threshold_with_too_few_episodes_goes_above_all_of_them():
    threshold, bound = calibration.conformal_threshold([0.3, 0.7, 0.5], 0.1)  # j = 4 > m = 3
    assert threshold == np.nextafter(0.7, 1.0) and bound == 0.25
    assert calibration.conformal_threshold([-np.inf, -np.inf], 0.5)[0] == 0.0  # episodes shorter than k


# ----------------------------------------------------------------------------- calibrate


@pytest.mark.parametrize("seed,target", [(3, 0.1), (4, 0.2), (5, 0.05)])
def test_threshold_for_budget_and_calibrate_match_plain_loops(seed, target):
    episodes = validation_set(seed, nominal=12, failures=6, spikes=2)
    for k, n in ((1, 1), (2, 3), (3, 4)):
        result = calibration.threshold_for_budget(episodes, k, n, target)
        threshold, bound = loop_threshold(episodes, k, n, target)
        assert result["threshold"] == threshold and result["conformal_bound"] == pytest.approx(bound, abs=1e-12)
        recall, delay, false_alarms = loop_detection(
            episodes, [loop_alarms(e.p_fail, threshold, k, n) for e in episodes])
        assert result["failure_detection_recall"] == pytest.approx(recall, nan_ok=True)
        assert result["failure_detection_delay"] == pytest.approx(delay, nan_ok=True)
        assert result["false_alarms_per_nominal_episode"] == pytest.approx(false_alarms)
        assert false_alarms <= target
    point = calibration.calibrate(episodes, target_false_alarms_per_episode=target)
    expected = loop_calibrate(episodes, target, GRID)
    assert {key: point[key] for key in expected} == pytest.approx(expected, abs=1e-12)
    assert point["chosen_on"] == "validation" and point["target_false_alarms_per_episode"] == target
    summary = calibration.summary(point).splitlines()
    assert summary[0] == f"alarm: {point['k']} of the last {point['n']} steps with p_fail >= {point['threshold']:.4f}"
    assert f"{point['num_nominal_episodes']} nominal episodes of the validation" in summary[1]
    assert summary[2].startswith("validation: failure_detection_recall ")
    assert point["meets_target"] == (point["conformal_bound"] <= target)
    assert point["conformal_bound_over_grid"] == pytest.approx(min(1.0, len(GRID) * point["conformal_bound"]))
    assert len(point["candidates"]) == len(GRID)
    json.dumps(point, allow_nan=False)  # NaN metrics are null


@pytest.mark.parametrize("seed,target", [(3, 0.1), (9, 0.2)])
def test_held_out_nominal_episodes_set_the_thresholds_and_validation_chooses(seed, target):
    """Every (k, n)'s threshold and bound come from the held-out nominal episodes, the choice from
    the validation recall at those thresholds (plain loops); the validation and held-out metrics
    are those at the chosen threshold."""
    validation = validation_set(seed, nominal=12, failures=6, spikes=2)
    held_out = validation_set(seed + 100, nominal=40, failures=0, spikes=2)
    point = calibration.calibrate(validation, target_false_alarms_per_episode=target, conformal_episodes=held_out,
                                  threshold_on="calibration split")
    expected = loop_calibrate(validation, target, GRID, held_out=held_out)
    assert {key: point[key] for key in expected} == pytest.approx(expected, abs=1e-12)
    assert point["conformal_bound_over_grid"] == pytest.approx(min(1.0, len(GRID) * expected["conformal_bound"]))
    assert (point["num_nominal_episodes"], point["num_failure_episodes"]) == (40, 6)
    assert point["threshold_on"] == "calibration split" and point["chosen_on"] == "validation"
    assert point["meets_target"] == (expected["conformal_bound"] <= target)
    k, n, threshold = point["k"], point["n"], point["threshold"]
    recall, delay, false_alarms = loop_detection(validation, [loop_alarms(e.p_fail, threshold, k, n)
                                                              for e in validation])
    assert point["validation"]["failure_detection_recall"] == pytest.approx(recall)
    assert point["validation"]["false_alarms_per_nominal_episode"] == pytest.approx(false_alarms)
    held_out_alarms = loop_detection(held_out, [loop_alarms(e.p_fail, threshold, k, n) for e in held_out])[2]
    assert point["held_out"]["false_alarms_per_nominal_episode"] == pytest.approx(held_out_alarms)
    assert held_out_alarms <= target
    assert point["held_out"]["failure_detection_recall"] is None  # no failure held out
    own = calibration.calibrate(validation, target_false_alarms_per_episode=target)
    assert own["threshold_on"] == "validation" and "held_out" not in own
    summary = calibration.summary(point).splitlines()
    assert "40 nominal episodes of the calibration split" in summary[1]
    assert summary[3].startswith("calibration split (held out): false_alarms_per_nominal_episode ")
    json.dumps(point, allow_nan=False)


def test_an_alarm_that_floods_the_held_out_runs_is_infeasible():
    """The phase-progress alarm wins on validation (it alone sees the drop) but fires on half the
    held-out nominal runs (their predicted phase goes back): infeasible with held-out thresholds,
    so the p_fail rule alone is chosen."""
    def phased(p_fail, phases, onset=None, episode_id=""):
        return dataclasses.replace(episode(p_fail, onset, episode_id), pred_phase=np.asarray(phases, np.int64),
                                   true_phase=np.asarray(phases, np.int64), instruction="task")
    forward = [1] * 5 + [2] * 5
    regress = [1] * 3 + [2] * 3 + [1] * 4
    validation = ([phased([0.1] * 10, forward, episode_id=f"nom{i}") for i in range(19)]
                  + [phased([0.1] * 10, regress, onset=5, episode_id="drop")]  # seen by the phase alone
                  + [phased([0.1] * 5 + [0.9] * 5, forward, onset=5, episode_id="stall")])
    held_out = [phased([0.1] * 10, regress if i % 2 else forward, episode_id=f"held{i}") for i in range(20)]
    ranks = {"task": {schema.PHASES[1]: 0.0, schema.PHASES[2]: 0.5}}
    alone = calibration.calibrate(validation, grid=[(1, 1)], phase_ranks=ranks, regress_grid=(2,), still_grid=())
    assert alone["progress"]["regress_steps"] == 2 and alone["validation"]["failure_detection_recall"] == 100.0
    point = calibration.calibrate(validation, grid=[(1, 1)], phase_ranks=ranks, regress_grid=(2,), still_grid=(),
                                  conformal_episodes=held_out)
    assert "progress" not in point and point["threshold"] == np.nextafter(0.1, 1.0)
    assert point["validation"]["failure_detection_recall"] == 50.0  # the p_fail rule alone misses the drop
    assert point["held_out"]["false_alarms_per_nominal_episode"] == 0.0
    flooded = next(c for c in point["candidates"] if c["regress_steps"] == 2)
    assert not flooded["feasible"]


def test_debounce_wins_when_nominal_runs_have_one_step_spikes():
    """Isolated spikes on good runs force the plain threshold above the failures' level; a
    2-of-n rule ignores them and detects every sustained failure."""
    episodes = validation_set(6, nominal=20, failures=10, spikes=2)
    point = calibration.calibrate(episodes, target_false_alarms_per_episode=0.1)
    plain = calibration.threshold_for_budget(episodes, 1, 1, 0.1)
    assert plain["failure_detection_recall"] < 100.0
    assert point["k"] >= 2 and point["validation"]["failure_detection_recall"] == 100.0
    assert point["validation"]["false_alarms_per_nominal_episode"] <= 0.1


def test_calibrate_needs_nominal_episodes_and_flags_an_unreachable_target():
    failures_only = [episode([0.1, 0.9, 0.9], onset=1)]
    with pytest.raises(ValueError, match="no nominal episode"):
        calibration.calibrate(failures_only)
    few = [episode([0.1, 0.2, 0.3]), episode([0.2, 0.6, 0.2]), episode([0.1, 0.9, 0.95], onset=1)]
    point = calibration.calibrate(few, target_false_alarms_per_episode=0.1, grid=[(1, 1)])
    assert not point["meets_target"] and point["conformal_bound"] == pytest.approx(1 / 3)
    assert point["threshold"] == np.nextafter(0.6, 1.0)
    assert point["validation"]["failure_detection_recall"] == 100.0


def test_detection_curve_matches_the_metrics_at_each_threshold():
    episodes = validation_set(8, nominal=6, failures=4)
    curve = calibration.detection_curve(episodes, 2, 3, max_points=30)
    assert curve["threshold"].size <= 31 and np.all(np.diff(curve["threshold"]) > 0)
    for index in (0, 7, curve["threshold"].size - 1):
        threshold = curve["threshold"][index]
        recall, _, false_alarms = loop_detection(episodes, [loop_alarms(e.p_fail, threshold, 2, 3)
                                                            for e in episodes])
        assert curve["failure_detection_recall"][index] == pytest.approx(recall)
        assert curve["false_alarms_per_nominal_episode"][index] == pytest.approx(false_alarms)
    assert curve["failure_detection_recall"][-1] == 0.0 and curve["false_alarms_per_nominal_episode"][-1] == 0.0


def test_calibrate_monitor_runs_a_predictor_over_the_validation_split(tmp_path):
    generated = make_synthetic_episodes(6, T=(10, 14), image_size=16, seed=2, id_prefix="val")
    path = write_synthetic_dataset(tmp_path, splits={"validation": generated}, image_size=16)
    config = DataConfig(dataset_dir=path, split="validation", cameras=("front", "wrist"), image_size=16, window=3,
                        context_delta=1, batch_size=4, shuffle=False, pairs=False)

    def labels_as_p_fail(batch):  # p_fail is 0.9 exactly on the failure steps, p_comp 0.95 on the completed ones
        p_fail = 0.05 + 0.85 * batch["failure"].astype(np.float32)
        return {"phase_probs": np.ones(batch["phase"].shape + (4,), np.float32) / 4, "p_fail": p_fail,
                "p_comp": 0.05 + 0.9 * batch["completion"].astype(np.float32)}

    written = tmp_path / "run" / offline.CALIBRATION_PREDICTIONS_FILE
    point = offline.calibrate_monitor(labels_as_p_fail, config, grid=[(1, 1), (2, 2)], predictions_path=written)
    chosen_on = report.read_predictions_csv(written)   # the predictions the point was chosen on
    assert len(chosen_on) == len(generated)
    for e in chosen_on:
        np.testing.assert_allclose(e.p_fail, 0.05 + 0.85 * e.true_fail, atol=1e-6)
    assert point["num_failure_episodes"] == sum(e.failure_type != "none" for e in generated) > 0
    assert point["validation"]["failure_detection_recall"] == 100.0
    assert point["validation"]["failure_detection_delay"] == 0.0 and (point["k"], point["n"]) == (1, 1)
    assert point["validation"]["false_alarms_per_nominal_episode"] == 0.0
    assert point["provenance"] == {"data": path, "split": "validation"}
    completion = point["completion"]
    assert any(e.failure_type == "none" for e in generated)        # so some episodes complete
    assert completion["steps"] == 1 and 0.05 < completion["threshold"] <= 0.95
    assert completion["validation"] == {"completion_recall": 100.0, "completion_delay": 0.0,
                                        "premature_per_episode": 0.0, "premature_episode_rate": 0.0}
    with pytest.raises(ValueError, match="never the test split"):
        offline.calibrate_monitor(labels_as_p_fail, dataclasses.replace(config, split="test"))

    # Held-out nominal runs (another dataset, split "calibration") on which the monitor is less
    # sure (p_fail 0.35): the thresholds chosen on validation are set there, above their scores.
    nominal = [e for e in make_synthetic_episodes(12, T=(10, 14), image_size=16, seed=5, id_prefix="cal")
               if e.failure_type == "none"]
    held_out_dir = write_synthetic_dataset(tmp_path / "held_out", splits={"calibration": nominal}, image_size=16)

    def less_sure_on_held_out(batch):
        outputs = labels_as_p_fail(batch)
        held_out = np.array([bytes(i).startswith(b"cal") for i in batch["episode_id"]])[:, None]
        return dict(outputs, p_fail=np.where(held_out, outputs["p_fail"] + 0.3, outputs["p_fail"]))

    held_out_csv = tmp_path / "run" / offline.HELD_OUT_PREDICTIONS_FILE
    point = offline.calibrate_monitor(less_sure_on_held_out, config, grid=[(1, 1), (2, 2)], predictions_path=written,
                                      conformal_config=dataclasses.replace(config, dataset_dir=held_out_dir,
                                                                           split="calibration"),
                                      conformal_predictions_path=held_out_csv)
    assert len(report.read_predictions_csv(held_out_csv)) == len(nominal) >= 3
    assert 0.35 < point["threshold"] < 0.36 and point["num_nominal_episodes"] == len(nominal)
    assert point["threshold_on"] == "calibration split" and point["held_out"]["false_alarms_per_nominal_episode"] == 0
    assert point["validation"]["failure_detection_recall"] == 100.0
    assert point["provenance"]["threshold_on"] == {"data": held_out_dir, "split": "calibration"}
    assert "threshold_on" not in point["completion"]  # premature "done" happens on failures too: validation's
    with pytest.raises(ValueError, match="never the test split"):
        offline.calibrate_monitor(labels_as_p_fail, config,
                                  conformal_config=dataclasses.replace(config, split="test"))


def assert_same_point(got, expected, where="point"):
    """Equal but for provenance, floats within the predictions CSV's rounding (6 decimals)."""
    if isinstance(expected, dict):
        assert set(got) == set(expected), where
        for key in expected:
            if key != "provenance":
                assert_same_point(got[key], expected[key], f"{where}.{key}")
    elif isinstance(expected, list):
        assert len(got) == len(expected), where
        for index, (a, b) in enumerate(zip(got, expected)):
            assert_same_point(a, b, f"{where}[{index}]")
    elif isinstance(expected, float):
        assert got == pytest.approx(expected, abs=1e-6, nan_ok=True), where
    else:
        assert got == expected, where


def test_recalibrate_run_chooses_again_from_the_predictions_a_calibration_wrote(tmp_path):
    """``runs.recalibrate_run`` (``launch.calibrate --from_predictions``), from the two CSVs of a
    calibration on held-out runs, gives the point ``calibrate_monitor`` chooses with the
    predictor, at the budget it was chosen for and at another one, without the predictor."""
    validation = make_synthetic_episodes(8, T=(10, 14), image_size=16, seed=4, id_prefix="val")
    config = DataConfig(dataset_dir=write_synthetic_dataset(tmp_path / "val", splits={"validation": validation},
                                                            image_size=16),
                        split="validation", cameras=("front", "wrist"), image_size=16, window=3, context_delta=1,
                        batch_size=4, shuffle=False, pairs=False)
    nominal = [e for e in make_synthetic_episodes(12, T=(10, 14), image_size=16, seed=6, id_prefix="cal")
               if e.failure_type == "none"]
    held_out = dataclasses.replace(config, split="calibration",
                                   dataset_dir=write_synthetic_dataset(tmp_path / "cal", splits={"calibration": nominal},
                                                                       image_size=16))

    def noisy_labels(batch):  # p_fail near the failure labels, p_comp near the completion ones
        wobble = 0.2 * np.sin(1.7 * batch["timestep"] + 0.3 * np.arange(batch["timestep"].shape[0])[:, None])
        return {"phase_probs": np.ones(batch["phase"].shape + (4,), np.float32) / 4,
                "p_fail": (0.3 + 0.4 * batch["failure"] + wobble).astype(np.float32),
                "p_comp": (0.1 + 0.8 * batch["completion"] + 0.5 * wobble).astype(np.float32)}

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    files = {"predictions_path": run / offline.CALIBRATION_PREDICTIONS_FILE,
             "conformal_predictions_path": run / offline.HELD_OUT_PREDICTIONS_FILE}
    chosen = {}
    for budget in (0.1, 0.3):
        with_predictor = offline.calibrate_monitor(noisy_labels, config, conformal_config=held_out, grid=[(1, 1), (2, 3)],
                                                   target_false_alarms_per_episode=budget, **files)
        with_predictor["provenance"].update(checkpoint=str(run), step=7)
        if budget == 0.1:
            runs.write_operating_point(run, with_predictor)
        again = runs.recalibrate_run(str(run), grid=[(1, 1), (2, 3)], target_false_alarms_per_episode=budget)
        assert_same_point(again, with_predictor)
        assert again["provenance"] == {**with_predictor["provenance"], "predictions": str(files["predictions_path"]),
                                       "held_out_predictions": str(files["conformal_predictions_path"])}
        assert runs.read_operating_point(run) == again
        chosen[budget] = (again["k"], again["n"], again["threshold"], again["validation"]["failure_detection_recall"])
    assert chosen[0.1] != chosen[0.3], chosen   # the budget changes the point
    assert again["threshold_on"] == "calibration split" and again["num_nominal_episodes"] == len(nominal)
    (run / "best" / "7").mkdir(parents=True)
    runs.recalibrate_run(str(run))                # the best params are still step 7's
    (run / "best" / "9").mkdir()
    with pytest.raises(ValueError, match="its predictions are of step 7, its best params now of step 9"):
        runs.recalibrate_run(str(run))
    shutil.rmtree(run / "best")
    files["conformal_predictions_path"].unlink()
    with pytest.raises(FileNotFoundError, match="held_out_predictions.csv is missing"):
        runs.recalibrate_run(str(run))
    (tmp_path / "bare").mkdir()
    (tmp_path / "bare" / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="calibrate it first"):
        runs.recalibrate_run(str(tmp_path / "bare"))


def test_operating_point_file_round_trip_through_the_run_directory(tmp_path):
    point = calibration.calibrate(validation_set(9, nominal=9, failures=3))
    path = runs.write_operating_point(str(tmp_path), point)
    assert path.endswith("operating_point.json") and runs.read_operating_point(str(tmp_path)) == point
    assert runs.read_operating_point(str(tmp_path / "elsewhere")) is None
    (tmp_path / "operating_point.json").write_text(json.dumps({"threshold": 0.5, "k": 2}))
    with pytest.raises(ValueError, match=r"operating_point.json: lacks \['n'\]"):
        runs.read_operating_point(str(tmp_path))
    with pytest.raises(ValueError, match="1 <= k <= n"):
        runs.write_operating_point(str(tmp_path), {"threshold": 0.5, "k": 0, "n": 1})
    with pytest.raises(ValueError, match=r"operating_point.json: completion: .*1 <= k <= n"):
        runs.write_operating_point(str(tmp_path), {"threshold": 0.5, "k": 1, "n": 1,
                                                   "completion": {"threshold": 0.9, "steps": 0}})
    with pytest.raises(ValueError, match="completion must hold threshold and steps"):
        runs.write_operating_point(str(tmp_path), {"threshold": 0.5, "k": 1, "n": 1, "completion": {"steps": 2}})


def test_bundle_carries_the_operating_point_and_streaming_reports_the_alarm(tmp_path):
    """export_bundle copies operating_point.json (checksummed); the streaming monitor's ``alarm``
    is ``alarm_sequence`` over the p_fail it returned so far, its ``done`` the completion rule
    over p_comp, and both restart with each episode."""
    tiny = tiny_monitor()
    point = {"threshold": 0.0, "k": 2, "n": 3, "chosen_on": "validation",   # any p_fail counts: alarms from t = 1
             "completion": {"threshold": 0.0, "steps": 3}}                   # any p_comp counts: done from t = 2
    bundle = load_bundle(export_tiny_bundle(str(tmp_path / "bundle"), tiny, operating_point=point))
    assert bundle.operating_point == point and "operating_point.json" in bundle.metadata["files"]
    monitor = StreamingMonitor(bundle, warm_up=False)
    rng = np.random.default_rng(0)
    for steps in (4, 2):
        monitor.reset("pick up the block")
        outputs = [monitor.step({camera: rng.integers(0, 256, (*bundle.image_hw, 3), dtype=np.uint8)
                                 for camera in bundle.cameras}) for _ in range(steps)]
        expected = calibration.alarm_sequence([out["p_fail"] for out in outputs], point)
        assert [out["alarm"] for out in outputs] == expected.tolist() == [False] + [True] * (steps - 1)
        done = calibration.alarm_sequence([out["p_comp"] for out in outputs], {"threshold": 0.0, "k": 3, "n": 3})
        assert [out["done"] for out in outputs] == done.tolist() == [False, False, True, True][:steps]
    with pytest.raises(BundleError, match="operating_point.json"):
        (tmp_path / "bundle" / "operating_point.json").write_text(json.dumps(dict(point, k=5)))
        load_bundle(str(tmp_path / "bundle"))


def _completion_episode(p_comp, completed_from, episode_id):
    steps = len(p_comp)
    true_comp = np.zeros(steps, np.int64) if completed_from is None else (np.arange(steps) >= completed_from).astype(int)
    zeros = np.zeros(steps, np.int64)
    return metrics.EpisodePredictions(zeros, zeros, np.zeros(steps), zeros, np.asarray(p_comp, float), true_comp,
                                      np.ones(steps, bool), completed_from is None, episode_id)


def test_completion_rule_is_chosen_against_premature_completions():
    """Declaring done before the first completed step is the completion rule's false alarm.
    Here (budget below 1 / (m + 1)) the threshold goes above every pre-completion score: with
    1 step that is A's spike 0.7, with 2 steps in a row B's 0.6, 0.6; 1 step declares A and C
    done at once (delay 0), 2 steps one step later, so 1 step wins."""
    episodes = [_completion_episode([0.1, 0.2, 0.7, 0.2, 0.3, 0.8, 0.9, 0.9, 0.9], 5, "A"),
                _completion_episode([0.1, 0.6, 0.6, 0.1, 0.3, 0.2], None, "B"),
                _completion_episode([0.1, 0.1, 0.2, 0.95, 0.95, 0.95], 3, "C")]
    pieces = calibration.completion_episodes(episodes)
    assert [(e.episode_id, len(e.p_fail), e.is_nominal) for e in pieces] == [
        ("A/nominal0", 5, True), ("A/event0", 9, False), ("B/nominal0", 6, True), ("C/nominal0", 3, True),
        ("C/event0", 6, False)]
    np.testing.assert_array_equal(pieces[1].p_fail, episodes[0].p_comp)
    assert metrics.failure_onset(pieces[1].true_fail, pieces[1].label_mask) == 5
    rule = calibration.calibrate_completion(episodes, target_premature_per_episode=0.01, max_steps=2)
    assert rule["steps"] == 1 and 0.7 < rule["threshold"] <= 0.8 and not rule["meets_target"]
    assert rule["validation"] == {"completion_recall": 100.0, "completion_delay": 0.0, "premature_per_episode": 0.0,
                                  "premature_episode_rate": 0.0}
    assert calibration.completion_metrics(episodes, rule) == rule["validation"]
    # At 0.65 for 1 step B's 0.6 stays below, but A's spike declares it done 3 steps early: one
    # premature completion over the 3 nominal pieces; A and C are still declared done at once.
    assert calibration.completion_metrics(episodes, {"threshold": 0.65, "steps": 1}) == pytest.approx({
        "completion_recall": 100.0, "completion_delay": 0.0, "premature_per_episode": 1 / 3,
        "premature_episode_rate": 100 / 3})
    only_two = calibration.calibrate(pieces, target_false_alarms_per_episode=0.01, grid=[(2, 2)])
    assert 0.6 < only_two["threshold"] <= 0.8 and only_two["validation"]["failure_detection_delay"] == 1.0
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        calibration.calibrate_completion(episodes, max_steps=0)
    summary = calibration.summary({"threshold": 0.5, "k": 1, "n": 1, "conformal_bound": 0.1,
                                   "target_false_alarms_per_episode": 0.1, "num_nominal_episodes": 9,
                                   "meets_target": True, "conformal_bound_over_grid": 0.5, "chosen_on": "validation",
                                   "validation": {key: 0 for key in calibration.DETECTION_KEYS}, "completion": rule})
    assert summary.splitlines()[-1].startswith(f"done: p_comp >= {rule['threshold']:.4f} for 1 steps in a row")
