"""Evaluation metrics against hand-computed cases and an independent slow AP loop."""

import numpy as np
import pytest

from rmjax import metrics


def slow_average_precision(scores, labels):
    """Independent loop: for each distinct threshold (high to low), predict score >= threshold."""
    positives = sum(labels)
    ap, previous_recall = 0.0, 0.0
    for threshold in sorted(set(scores), reverse=True):
        predicted = [score >= threshold for score in scores]
        hits = sum(1 for p, y in zip(predicted, labels) if p and y == 1)
        precision, recall = hits / sum(predicted), hits / positives
        ap += (recall - previous_recall) * precision
        previous_recall = recall
    return ap


def test_average_precision_with_ties_by_hand():
    # scores 0.9 | 0.8 0.8 0.8 | 0.3 with labels 1 | 0 1 1 | 0 (P = 3 positives):
    #   threshold 0.9: tp 1, predicted 1 -> precision 1,   recall 1/3
    #   threshold 0.8: tp 3, predicted 4 -> precision 3/4, recall 1
    #   threshold 0.3: tp 3, predicted 5 -> precision 3/5, recall 1 (no recall gain)
    #   AP = 1/3 * 1 + (1 - 1/3) * 3/4 = 1/3 + 1/2 = 5/6.
    # Breaking the tie by order would give 1.0 (positives first) or (1 + 2/3 + 3/4)/3 = 0.806.
    scores = np.array([0.9, 0.8, 0.8, 0.8, 0.3])
    labels = np.array([1, 0, 1, 1, 0])
    assert metrics.average_precision(scores, labels) == pytest.approx(5 / 6, abs=1e-12)
    for permutation in ([4, 3, 2, 1, 0], [1, 0, 3, 4, 2], [2, 3, 1, 0, 4]):
        assert metrics.average_precision(scores[permutation], labels[permutation]) == pytest.approx(
            5 / 6, abs=1e-12)
    # One score for everything: one threshold, AP = prevalence.
    assert metrics.average_precision(np.full(4, 0.5), [1, 0, 0, 1]) == pytest.approx(0.5)
    assert np.isnan(metrics.average_precision([0.2, 0.7], [0, 0]))


def test_average_precision_matches_slow_loop_on_random_inputs():
    rng = np.random.default_rng(0)
    for trial in range(30):
        size = int(rng.integers(1, 60))
        scores = np.round(rng.random(size), 1 if trial % 2 else 3)   # many ties on odd trials
        labels = (rng.random(size) < 0.4).astype(int)
        if labels.sum() == 0:
            labels[0] = 1
        assert metrics.average_precision(scores, labels) == pytest.approx(
            slow_average_precision(list(scores), list(labels)), abs=1e-12)


def test_spurious_switch_counts_by_hand():
    true = np.array([0, 0, 0, 1, 1, 1])
    pred = np.array([0, 1, 0, 1, 1, 2])
    # Pairs with unchanged truth: (0,1) (1,2) (3,4) (4,5); prediction changes in (0,1) (1,2) (4,5).
    assert metrics.spurious_switch_counts(true, pred, np.ones(6, bool)) == (3, 4)
    # Step 1 unlabelled: pairs (0,1) and (1,2) drop out.
    assert metrics.spurious_switch_counts(true, pred, np.array([1, 0, 1, 1, 1, 1], bool)) == (1, 2)


def test_segments_levenshtein_and_edit_score_by_hand():
    assert metrics.segments([0, 0, 1, 1, 1, 2]) == [(0, 0, 2), (1, 2, 5), (2, 5, 6)]
    assert metrics.segments([0, 0, 1, 0], background=[0]) == [(1, 2, 3)]
    assert metrics.levenshtein([0, 1, 0, 1, 2], [0, 1, 2]) == 2
    assert metrics.levenshtein([], [3, 4]) == 2
    assert metrics.levenshtein([1, 2, 3], [1, 3, 3]) == 1
    # Truth segments 0 1 2; prediction segments 0 1 0 1 2: 2 deletions, 1 - 2/5 = 0.6.
    true = [0, 0, 1, 1, 1, 2, 2]
    pred = [0, 1, 0, 1, 1, 2, 2]
    assert metrics.edit_score(pred, true) == pytest.approx(0.6)
    assert metrics.edit_score(true, true) == 1.0
    assert metrics.edit_score([0, 0], [0, 0], background=[0]) == 1.0


def test_segment_f1_counts_by_hand():
    true = [0, 0, 0, 0, 1, 1, 1, 1, 1, 1]   # segments 0:[0,4) 1:[4,10)
    pred = [0, 0, 0, 1, 1, 1, 0, 0, 0, 0]   # segments 0:[0,3) 1:[3,6) 0:[6,10)
    # IoUs: 0:[0,3) vs [0,4) = 3/4; 1:[3,6) vs [4,10) = 2/7 = 0.286; 0:[6,10) vs [0,4) = 0.
    assert metrics.segment_f1_counts(pred, true, 0.10) == (2, 1, 0)
    assert metrics.segment_f1_counts(pred, true, 0.25) == (2, 1, 0)
    assert metrics.segment_f1_counts(pred, true, 0.50) == (1, 2, 1)
    # A true segment already matched cannot be matched again (MS-TCN rule).
    assert metrics.segment_f1_counts([0, 1, 0], [0, 0, 0], 0.1) == (1, 2, 0)
    assert metrics.f1_from_counts(2, 1, 0) == pytest.approx(0.8)
    assert metrics.f1_from_counts(1, 2, 1) == pytest.approx(0.4)
    assert metrics.f1_from_counts(0, 3, 0) == 0.0


def episode(true_phase, pred_phase, p_fail=None, true_fail=None, p_comp=None, true_comp=None,
            label_mask=None, is_nominal=True):
    steps = len(true_phase)
    return {
        "true_phase": np.asarray(true_phase), "pred_phase": np.asarray(pred_phase),
        "p_fail": np.zeros(steps) if p_fail is None else np.asarray(p_fail, float),
        "true_fail": np.zeros(steps, int) if true_fail is None else np.asarray(true_fail),
        "p_comp": np.linspace(0, 1, steps) if p_comp is None else np.asarray(p_comp, float),
        "true_comp": (np.arange(steps) >= steps - 1).astype(int) if true_comp is None
        else np.asarray(true_comp),
        "label_mask": np.ones(steps, bool) if label_mask is None else np.asarray(label_mask, bool),
        "is_nominal": is_nominal,
    }


def test_detection_delay_and_false_alarms_by_hand():
    episodes = [
        # Failure from step 3; the alarm at step 0 precedes the onset and does not count;
        # p_fail first >= 0.5 at or after the onset at step 5 -> delay 2.
        episode([0] * 7, [0] * 7, p_fail=[0.6, 0.1, 0.2, 0.3, 0.4, 0.7, 0.9],
                true_fail=[0, 0, 0, 1, 1, 1, 1], is_nominal=False),
        # Failure from step 2 (the unlabelled 1 at step 0 is ignored); never detected.
        episode([0] * 4, [0] * 4, p_fail=[0.9, 0.2, 0.2, 0.2], true_fail=[1, 0, 1, 1],
                label_mask=[0, 1, 1, 1], is_nominal=False),
        # Alarm exactly at the onset (p_fail == threshold): delay 0.
        episode([0] * 3, [0] * 3, p_fail=[0.1, 0.5, 0.2], true_fail=[0, 1, 1], is_nominal=False),
        # Nominal: rising edges of p_fail >= 0.5 at steps 0, 3 and 5 -> 3 false alarms.
        episode([0] * 6, [0] * 6, p_fail=[0.6, 0.7, 0.2, 0.55, 0.1, 0.9]),
        # Nominal, quiet.
        episode([0] * 5, [0] * 5, p_fail=[0.1] * 5),
    ]
    assert list(metrics.alarm_onsets(np.array([0.6, 0.7, 0.2, 0.55, 0.1, 0.9]) >= 0.5)) == [0, 3, 5]
    assert metrics.failure_onset(np.array([1, 0, 1, 1]), np.array([0, 1, 1, 1], bool)) == 2
    assert metrics.detection_delay(np.array([False, False]), 0) is None
    assert metrics.detection_delay(np.array([True, False, False, True]), 1) == 2
    report = metrics.compute_report(episodes, threshold=0.5)
    assert report["num_failure_episodes"] == 3 and report["num_nominal_episodes"] == 2
    assert report["failure_detection_delay"] == pytest.approx((2 + 0) / 2)
    assert report["failure_detection_recall"] == pytest.approx(100 * 2 / 3)
    assert report["false_alarms_per_nominal_episode"] == pytest.approx(3 / 2)
    assert report["false_alarm_episode_rate"] == pytest.approx(100 * 1 / 2)
    # Given alarm sequences replace the threshold: only the quiet nominal episode alarms, twice.
    alarms = [np.zeros(len(e["p_fail"]), bool) for e in episodes]
    alarms[2][2] = True                                   # failure 3: detected one step after onset
    alarms[4][[1, 3]] = True
    report = metrics.compute_report(episodes, threshold=0.5, alarms=alarms)
    assert report["failure_detection_recall"] == pytest.approx(100 / 3)
    assert report["failure_detection_delay"] == 1.0
    assert report["false_alarms_per_nominal_episode"] == 1.0 and report["false_alarm_episode_rate"] == 50.0
    with pytest.raises(ValueError, match="alarms must be bool"):
        metrics.compute_report(episodes, alarms=[a.astype(int) for a in alarms])


def test_compute_report_by_hand():
    episodes = [
        # true 0 0 0 1 | pred 0 0 1 1, step 4 unlabelled (its values must not count).
        episode([0, 0, 0, 1, 5], [0, 0, 1, 1, 0], p_comp=[0.1, 0.2, 0.2, 0.9, 0.0],
                true_comp=[0, 0, 1, 1, 0], label_mask=[1, 1, 1, 1, 0]),
        # true 2 2 3 | pred 2 2 3: perfect.
        episode([2, 2, 3], [2, 2, 3], p_fail=[0.2, 0.8, 0.9], true_fail=[0, 1, 1],
                p_comp=[0.3, 0.3, 0.3], true_comp=[0, 0, 0], is_nominal=False),
    ]
    report = metrics.compute_report(episodes)
    # 7 labelled steps, 6 right.
    assert report["num_labelled_steps"] == 7
    assert report["phase_accuracy"] == pytest.approx(100 * 6 / 7)
    # Recall per true class: 0 -> 2/3, 1 -> 1, 2 -> 1, 3 -> 1 (class 5 only at an unlabelled step).
    assert report["phase_macro_recall"] == pytest.approx(100 * (2 / 3 + 3) / 4)
    # Pooled completion scores 0.1 0.2 0.2 0.9 0.3 0.3 0.3 with labels 0 0 1 1 0 0 0:
    # 0.9 -> P 1 R 1/2; 0.3 -> P 1/4 R 1/2; 0.2 -> P 2/6 R 1; AP = 1/2 + 1/2 * 1/3 = 2/3.
    assert report["completion_ap"] == pytest.approx(100 * 2 / 3)
    # Failure scores 0 0 0 0 0.2 0.8 0.9 with labels 0 0 0 0 0 1 1: perfect ranking.
    assert report["failure_ap"] == pytest.approx(100.0)
    # Unchanged-truth pairs: (0,1) (1,2) in ep 1 (pred changes in (1,2)); (0,1) in ep 2.
    assert report["spurious_switch_rate"] == pytest.approx(100 * 1 / 3)
    # Edit: ep 1 segments 0 1 vs 0 1 -> 100; ep 2 -> 100.
    assert report["edit_score"] == pytest.approx(100.0)
    # F1, ep 1: pred 0:[0,2) vs 0:[0,3) IoU 2/3, pred 1:[2,4) vs 1:[3,4) IoU 1/2; ep 2 perfect.
    assert report["f1@10"] == pytest.approx(100.0) and report["f1@50"] == pytest.approx(100.0)
    assert report["failure_detection_delay"] == 0.0       # onset step 1, p_fail 0.8
    assert report["failure_detection_recall"] == 100.0
    assert report["false_alarms_per_nominal_episode"] == 0.0
    # Pooled F1 over episodes, and the per-episode mean of the edit score.
    episodes[0] = episode([0] * 4 + [1] * 6, [0, 0, 0, 1, 1, 1, 0, 0, 0, 0])
    report = metrics.compute_report(episodes)
    # ep 1 at IoU 0.5: tp 1 fp 2 fn 1; ep 2: tp 2. Pooled P 3/5, R 3/4 -> F1 2/3.
    assert report["f1@50"] == pytest.approx(100 * 2 / 3)
    # at IoU 0.1: ep 1 tp 2 fp 1; pooled P 4/5, R 1 -> F1 8/9.
    assert report["f1@10"] == pytest.approx(100 * 8 / 9)
    # ep 1 segments 0 1 0 vs 0 1 -> 1 - 1/3; ep 2 -> 1. Mean over episodes.
    assert report["edit_score"] == pytest.approx(100 * (2 / 3 + 1) / 2)


def test_compute_report_keys_and_undefined_metrics():
    report = metrics.compute_report([episode([0, 1], [0, 1], true_comp=[0, 0])])
    for key in ("phase_accuracy", "phase_macro_recall", "completion_ap", "failure_ap",
                "spurious_switch_rate", "edit_score", "f1@10", "f1@25", "f1@50",
                "failure_detection_delay", "failure_detection_recall",
                "false_alarms_per_nominal_episode"):
        assert key in report
    assert np.isnan(report["completion_ap"]) and np.isnan(report["failure_ap"])
    assert np.isnan(report["failure_detection_recall"])
    assert np.isnan(report["spurious_switch_rate"])   # no pair with unchanged truth


def test_phase_confusion_matches_a_loop_over_labelled_steps():
    rng = np.random.default_rng(4)
    episodes = []
    for _ in range(6):
        steps = int(rng.integers(1, 30))
        episodes.append(episode(rng.integers(0, 5, steps), rng.integers(0, 5, steps),
                                label_mask=rng.random(steps) < 0.7))
    counts = metrics.phase_confusion(episodes, 5)
    expected = np.zeros((5, 5), int)
    for e in episodes:
        for true, pred, labelled in zip(e["true_phase"], e["pred_phase"], e["label_mask"]):
            if labelled:
                expected[true, pred] += 1
    np.testing.assert_array_equal(counts, expected)
    assert counts.dtype == np.int64
    # Its diagonal is what phase_accuracy counts.
    assert 100 * np.trace(counts) / counts.sum() == pytest.approx(metrics.compute_report(episodes)["phase_accuracy"])
    with pytest.raises(ValueError, match=r"phase indices outside \[0, 3\)"):
        metrics.phase_confusion(episodes, 3)


def test_phase_accuracy_by_part_by_hand_and_against_a_loop():
    # Nominal: true 0 0 0 1 1 1, pred 0 1 0 1 1 0; the change sits at 2.5, so steps 0-5 are all
    # within 2.5 of it (near); with boundary_steps 0.5 only steps 2 and 3 are near.
    nominal = episode([0, 0, 0, 1, 1, 1], [0, 1, 0, 1, 1, 0])
    # Failure from step 3 (step 5 unlabelled): true 2 2 2 2 2 | 2, pred 2 2 3 3 3 | 0, no change.
    failed = episode([2] * 6, [2, 2, 3, 3, 3, 0], true_fail=[0, 0, 0, 1, 1, 1],
                     label_mask=[1, 1, 1, 1, 1, 0], is_nominal=False)
    parts = metrics.phase_accuracy_by_part([nominal, failed], boundary_steps=0.5)
    assert parts["nominal"] == {"phase_accuracy": pytest.approx(100 * 4 / 6), "num_steps": 6}
    assert parts["failure_before_onset"] == {"phase_accuracy": pytest.approx(100 * 2 / 3), "num_steps": 3}
    assert parts["failure_from_onset"] == {"phase_accuracy": 0.0, "num_steps": 2}
    assert parts["near_boundary"] == {"phase_accuracy": pytest.approx(100 * 2 / 2), "num_steps": 2}
    assert parts["away_from_boundary"] == {"phase_accuracy": pytest.approx(100 * 4 / 9), "num_steps": 9}
    assert np.isnan(metrics.phase_accuracy_by_part([nominal])["failure_from_onset"]["phase_accuracy"])
    # Against a loop on random episodes (default: 3 steps either side of a change are near).
    rng = np.random.default_rng(5)
    episodes = []
    for index in range(8):
        steps = int(rng.integers(2, 25))
        onset = int(rng.integers(0, steps))
        episodes.append(episode(np.repeat(rng.integers(0, 4, 4), 7)[:steps], rng.integers(0, 4, steps),
                                true_fail=(np.arange(steps) >= onset).astype(int) * (index % 2),
                                label_mask=rng.random(steps) < 0.8, is_nominal=index % 2 == 0))
    parts = metrics.phase_accuracy_by_part(episodes)
    near = [0, 0]
    for e in episodes:
        true = [int(t) for t, m in zip(e["true_phase"], e["label_mask"]) if m]
        pred = [int(p) for p, m in zip(e["pred_phase"], e["label_mask"]) if m]
        changes = [i + 0.5 for i in range(len(true) - 1) if true[i] != true[i + 1]]
        for i in range(len(true)):
            if any(abs(i - c) <= 2.5 for c in changes):
                near[0] += true[i] == pred[i]
                near[1] += 1
    assert parts["near_boundary"]["num_steps"] == near[1]
    assert parts["near_boundary"]["phase_accuracy"] == pytest.approx(100 * near[0] / near[1])
    total = sum(int(e["label_mask"].sum()) for e in episodes)
    assert parts["near_boundary"]["num_steps"] + parts["away_from_boundary"]["num_steps"] == total
    assert sum(parts[k]["num_steps"] for k in ("nominal", "failure_before_onset", "failure_from_onset")) == total


def test_failure_onset_profile_by_hand_and_against_a_loop():
    # Failure from step 2 of 5: p_fail .1 .3 | .2 .6 .7 (before 2 steps, after 3); a second from
    # step 0 (nothing before it: counted as a rise); nominal episodes peak at .4 and .8.
    failed = episode([0] * 5, [0] * 5, true_fail=[0, 0, 1, 1, 1], p_fail=[0.1, 0.3, 0.2, 0.6, 0.7], is_nominal=False)
    at_start = episode([0] * 3, [0] * 3, true_fail=[1, 1, 1], p_fail=[0.05, 0.1, 0.2], is_nominal=False)
    nominal = [episode([0] * 3, [0] * 3, p_fail=[0.1, 0.4, 0.2]), episode([0] * 2, [0] * 2, p_fail=[0.8, 0.0])]
    profile = metrics.failure_onset_profile([failed, at_start, *nominal], before=2, after=3)
    np.testing.assert_array_equal(profile["offsets"], [-2, -1, 0, 1, 2])
    np.testing.assert_allclose(profile["failure_mean"], [0.1, 0.3, 0.125, 0.35, 0.45])
    np.testing.assert_array_equal(profile["failure_count"], [1, 1, 2, 2, 2])
    np.testing.assert_allclose(profile["nominal_max"], [0.4, 0.8])
    assert profile["rises_after_onset"] == 100.0       # .7 > .3, and the onset at step 0
    assert profile["above_nominal_median"] == 50.0     # median .6: .7 above, .2 not
    # Against a loop on random episodes.
    rng = np.random.default_rng(3)
    episodes = []
    for index in range(10):
        steps = int(rng.integers(3, 30))
        onset = int(rng.integers(0, steps)) if index % 3 else steps
        episodes.append(episode([0] * steps, [0] * steps, true_fail=(np.arange(steps) >= onset).astype(int),
                                p_fail=rng.random(steps), is_nominal=onset == steps))
    profile = metrics.failure_onset_profile(episodes, before=4, after=6)
    for i, offset in enumerate(range(-4, 6)):
        values = []
        for e in episodes:
            onsets = [t for t in range(len(e["true_fail"])) if e["true_fail"][t] == 1]
            if onsets and 0 <= onsets[0] + offset < len(e["p_fail"]):
                values.append(e["p_fail"][onsets[0] + offset])
        assert profile["failure_count"][i] == len(values)
        if values:
            assert profile["failure_mean"][i] == pytest.approx(sum(values) / len(values))
            assert profile["failure_q25"][i] == pytest.approx(np.quantile(values, 0.25))
    assert sorted(max(e["p_fail"]) for e in episodes if e["is_nominal"]) == pytest.approx(profile["nominal_max"])
    empty = metrics.failure_onset_profile(nominal)
    assert np.isnan(empty["rises_after_onset"]) and np.all(np.isnan(empty["failure_mean"]))
    with pytest.raises(ValueError, match="after >= 1"):
        metrics.failure_onset_profile(nominal, after=0)


def test_bad_episodes_raise_clear_errors():
    good = episode([0, 1, 1], [0, 1, 1])
    with pytest.raises(ValueError, match="different lengths"):
        metrics.compute_report([dict(good, p_fail=np.zeros(2))])
    with pytest.raises(ValueError, match="p_comp must be finite probabilities"):
        metrics.compute_report([dict(good, p_comp=np.array([0.1, 1.5, 0.2]))])
    with pytest.raises(ValueError, match="is_nominal but true_fail"):
        metrics.compute_report([dict(good, true_fail=np.array([0, 1, 1]))])
    with pytest.raises(ValueError, match="label_mask must be bool"):
        metrics.compute_report([dict(good, label_mask=np.ones(3, int))])
    with pytest.raises(ValueError, match="unknown fields"):
        metrics.compute_report([dict(good, extra=1)])
    with pytest.raises(ValueError, match="no episodes"):
        metrics.compute_report([])
