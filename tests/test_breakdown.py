"""predictions.csv read back (rmjax.evaluation.report) and the per-failure-type detection of
data_pipelines/metaworld/breakdown.py, against counts worked out by hand on three episodes of
the tiny benchmark plan. Tolerance: the CSV keeps 6 decimals, so probabilities round-trip to
5e-7."""

from __future__ import annotations


import numpy as np
import pytest

from data_pipelines.metaworld import breakdown
from rmjax.data.schema import PHASES
from rmjax.evaluation import report
from rmjax.evaluation.runner import EpisodeResult
from rmjax.metrics import EpisodePredictions

T = 10
RULE = {"threshold": 0.5, "k": 2, "n": 3}


def _episode(episode_id, p_fail, onset=None):
    true_fail = np.zeros(T, np.int64)
    if onset is not None:
        true_fail[onset:] = 1
    phases = np.arange(T) % len(PHASES)
    return EpisodePredictions(true_phase=phases, pred_phase=phases[::-1].copy(), p_fail=np.asarray(p_fail),
                              true_fail=true_fail, p_comp=np.linspace(0.0, 1.0, T), true_comp=(np.arange(T) > 7) * 1,
                              label_mask=np.arange(T) != 4, is_nominal=onset is None, episode_id=episode_id)


@pytest.fixture
def episodes():
    rising = np.r_[np.full(5, 0.1), np.full(5, 0.9)]          # failure at 3; alarm (2 of 3) from step 6
    flat = np.full(T, 0.2)                                      # a failure never alarmed
    blip = np.r_[0.1, 0.1, 0.7, 0.8, np.full(6, 0.1)]          # nominal: one alarm (steps 3-4)
    return [_episode("pick-place-test-001", rising, onset=3),     # drop
            _episode("peg-insert-side-test-002", flat, onset=2),  # arm_stall
            _episode("pick-place-test-000", blip)]                # none


def test_predictions_csv_round_trips(episodes, tmp_path):
    results = [EpisodeResult(e.episode_id, "an instruction", e, np.zeros((T, len(PHASES)), np.float32), {})
               for e in episodes]
    path = report.write_predictions_csv(tmp_path / report.PREDICTIONS_FILE, results)
    for before, after in zip(episodes, report.read_predictions_csv(path), strict=True):
        assert after.episode_id == before.episode_id and after.is_nominal == before.is_nominal
        for name in ("true_phase", "pred_phase", "true_fail", "true_comp", "label_mask"):
            np.testing.assert_array_equal(getattr(after, name), getattr(before, name), err_msg=name)
        for name in ("p_fail", "p_comp"):
            np.testing.assert_allclose(getattr(after, name), getattr(before, name), atol=5e-7, err_msg=name)
    text = (tmp_path / report.PREDICTIONS_FILE).read_text().replace(",reach,", ",flying,", 1)
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(ValueError, match=r"bad.csv: episode .* unknown phase 'flying'"):
        report.read_predictions_csv(tmp_path / "bad.csv")


def test_detection_per_failure_type_matches_the_hand_count(episodes, tmp_path):
    types = breakdown.failure_types("tiny")
    by_type = breakdown.detection_by_type(episodes, RULE, types)
    assert set(by_type) == {"drop", "arm_stall", "none"}
    assert by_type["drop"]["failure_detection_recall"] == 100.0
    assert by_type["drop"]["failure_detection_delay"] == 3.0        # alarm at 6, onset 3
    assert by_type["arm_stall"]["failure_detection_recall"] == 0.0
    assert by_type["none"]["false_alarms_per_nominal_episode"] == 1.0
    table = breakdown.breakdown_markdown({"run_a": by_type})
    assert "| drop | 1/1 detected, delay 3.0 |" in table and "| arm_stall | 0/1 detected |" in table
    assert "| none | 1 FA / 1 nominal |" in table

    eval_dir = tmp_path / "run_a" / "eval"
    results = [EpisodeResult(e.episode_id, "", e, np.zeros((T, len(PHASES)), np.float32), {}) for e in episodes]
    report.write_predictions_csv(eval_dir / report.PREDICTIONS_FILE, results)
    metric_values = {key: 0.0 for key, _ in report.TABLE_COLUMNS}
    report.write_report(str(eval_dir / report.REPORT_FILE),
                        report.build_report(metric_values, threshold=0.5, provenance={}, operating_point=RULE))
    assert breakdown.main([str(eval_dir), "--preset", "tiny", "--out", str(tmp_path / "t.md")]) == table
    assert (tmp_path / "t.md").read_text() == table

    with pytest.raises(ValueError, match="not in the benchmark plan"):
        breakdown.detection_by_type([_episode("push-test-999", np.zeros(T))], RULE, types)
