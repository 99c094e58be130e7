"""Offline evaluation metrics of the monitor (paper "Metrics" / "Offline Evaluation"), in NumPy.

Input: per-timestep predictions of whole episodes, in time order (the monitor's final-readout
prediction at every step, computed causally over that step's window). ``compute_report``
returns the paper's metrics plus the segmental MS-TCN metrics and failure-detection timing:

  phase_accuracy         % of labelled steps whose predicted phase is right (pooled over episodes)
  phase_macro_recall     mean per-class recall over the classes present in the labelled truth
  completion_ap, failure_ap   average precision as sklearn defines it (pooled labelled steps)
  spurious_switch_rate   % of adjacent labelled pairs with an unchanged TRUE phase whose
                         PREDICTED phase changes (pooled over episodes)
  edit_score             MS-TCN normalised segmental Levenshtein score, mean over episodes
  f1@10, f1@25, f1@50    MS-TCN segmental F1: tp/fp/fn summed over episodes, then F1
  failure_detection_delay   mean steps from onset to detection over detected failure episodes
  failure_detection_recall  % of failure episodes detected at or after onset
  false_alarms_per_nominal_episode   rising edges of the alarm per nominal episode
                                     (a count, not a percent)
  false_alarm_episode_rate  % of nominal episodes with at least one false alarm

``phase_confusion`` gives the counts behind the phase metrics: labelled steps per (true,
predicted) phase, pooled over episodes; ``phase_accuracy_by_part`` the phase accuracy on parts
of the labelled steps (nominal episodes, failure episodes before / from the onset, steps near /
away from a true phase change), to tell where the errors are; ``failure_onset_profile`` how
p_fail moves at a failure's onset against the nominal episodes' largest p_fail (whether the
failure head separates the two at all).

Rates are percent (0-100); delays are steps. A metric with nothing to average (no positive
label for an AP, no failure episode, ...) is NaN and logged as a warning.

Conventions (documented choices):
- Only steps with ``label_mask`` True carry ground truth. Segmental metrics (edit, F1) run on
  the sequence of labelled steps of an episode (unlabelled steps dropped). Every phase,
  "none" included, forms segments (``background_phases`` can exclude some, as MS-TCN does).
- Segments are half-open [start, end). (MS-TCN's reference code ends an episode's last
  segment at T-1 instead of T, an off-by-one we do not copy.)
- The alarm of an episode is a bool [T] sequence: ``rmjax.evaluation.calibration.alarm_sequence``
  (the k-of-n rule of a run's operating point), passed to ``compute_report`` as ``alarms``;
  without it, ``p_fail >= threshold`` (that rule with k = n = 1).
- A failure episode is one with at least one labelled step with true_fail = 1; its onset is
  the first such step. It is detected at the first step t >= onset with an alarm (an alarm
  already raised at the onset gives delay 0); none -> missed.
- A false alarm is a rising edge of the alarm in a nominal episode, over all of its steps: the
  first step counts if the alarm is already raised there.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

F1_THRESHOLDS = (0.10, 0.25, 0.50)
# failure_onset_profile's window: steps before and from a failure's onset.
ONSET_BEFORE, ONSET_AFTER = 4, 16


@dataclasses.dataclass
class EpisodePredictions:
    """Per-step ground truth and monitor predictions of one episode, all [T] in time order."""

    true_phase: np.ndarray   # int [T]
    pred_phase: np.ndarray   # int [T]
    p_fail: np.ndarray       # float [T] in [0, 1]
    true_fail: np.ndarray    # {0, 1} [T]
    p_comp: np.ndarray       # float [T] in [0, 1]
    true_comp: np.ndarray    # {0, 1} [T]
    label_mask: np.ndarray   # bool [T]
    is_nominal: bool         # a nominal run (no failure); its alarms are false alarms
    episode_id: str = ""
    instruction: str = ""    # the task instruction the monitor was given (the progress alarm's key)
    # float [T] or None: mean |frame t - frame t-1| of the monitor's input frames in intensity
    # levels, +inf at t = 0 (rmjax.evaluation.motion; the stillness alarm's input)
    frame_change: np.ndarray | None = None
    # float [T] or None: |the arm's command| behind frame t (the previous step's action, every dim
    # but the gripper), +inf at t = 0 (the stillness alarm's motion gate)
    arm_command: np.ndarray | None = None

    def __post_init__(self):
        where = f"episode {self.episode_id!r}" if self.episode_id else "episode"
        arrays = {}
        for name in ("true_phase", "pred_phase", "p_fail", "true_fail", "p_comp", "true_comp",
                     "label_mask"):
            value = np.asarray(getattr(self, name))
            if value.ndim != 1:
                raise ValueError(f"{where}: {name} must be 1-D [T], got shape {value.shape}")
            arrays[name] = value
        lengths = {name: len(value) for name, value in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"{where}: fields have different lengths {lengths}")
        if arrays["label_mask"].dtype != np.bool_:
            raise ValueError(f"{where}: label_mask must be bool, got {arrays['label_mask'].dtype}")
        for name in ("true_phase", "pred_phase"):
            if not np.issubdtype(arrays[name].dtype, np.integer):
                raise ValueError(f"{where}: {name} must be integer, got {arrays[name].dtype}")
        for name in ("p_fail", "p_comp"):
            value = arrays[name].astype(np.float64)
            if not (np.all(np.isfinite(value)) and np.all((value >= 0) & (value <= 1))):
                raise ValueError(f"{where}: {name} must be finite probabilities in [0, 1]")
            arrays[name] = value
        labelled = arrays["label_mask"]
        for name in ("true_fail", "true_comp"):
            if not np.isin(arrays[name][labelled], (0, 1)).all():
                raise ValueError(f"{where}: {name} must be 0 or 1 at labelled steps")
            arrays[name] = arrays[name].astype(np.int64)
        for name, value in arrays.items():
            setattr(self, name, value)
        for name in ("frame_change", "arm_command"):
            if getattr(self, name) is not None:
                value = np.asarray(getattr(self, name), np.float64)
                if value.shape != arrays["p_fail"].shape:
                    raise ValueError(f"{where}: {name} must be [T={len(arrays['p_fail'])}], got shape {value.shape}")
                if np.any(np.isnan(value)) or np.any(value < 0):
                    raise ValueError(f"{where}: {name} must hold values >= 0 (+inf at the first step), no NaN")
                setattr(self, name, value)
        self.is_nominal = bool(self.is_nominal)
        if self.is_nominal and np.any(self.true_fail[labelled] == 1):
            raise ValueError(f"{where}: is_nominal but true_fail is 1 at a labelled step")


def as_episode(episode: EpisodePredictions | Mapping[str, Any]) -> EpisodePredictions:
    """Accepts an ``EpisodePredictions`` or a mapping with its field names."""
    if isinstance(episode, EpisodePredictions):
        return episode
    names = {field.name for field in dataclasses.fields(EpisodePredictions)}
    unknown = set(episode) - names
    if unknown:
        raise ValueError(f"episode: unknown fields {sorted(unknown)}; expected {sorted(names)}")
    return EpisodePredictions(**episode)


# ----------------------------------------------------------------------------- ranking


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """sklearn's average_precision_score: sum_n (R_n - R_{n-1}) P_n, as a fraction.

    The thresholds are the distinct scores in decreasing order; equal scores form ONE
    threshold (ties are not broken by order). NaN if there is no positive label.
    scores: [N] float, labels: [N] {0, 1}.
    """
    scores = np.asarray(scores, np.float64).ravel()
    labels = np.asarray(labels).ravel()
    if scores.shape != labels.shape:
        raise ValueError(f"average_precision: scores {scores.shape} vs labels {labels.shape}")
    if not np.any(labels == 1):
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    scores, labels = scores[order], (labels[order] == 1)
    last_of_each_score = np.r_[np.nonzero(np.diff(scores))[0], scores.size - 1]
    true_positives = np.cumsum(labels)[last_of_each_score]
    predicted_positives = last_of_each_score + 1
    precision = true_positives / predicted_positives
    recall = true_positives / true_positives[-1]
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


# ----------------------------------------------------------------------------- segments


def segments(labels: Sequence[int], background: Iterable[int] = ()) -> list[tuple[int, int, int]]:
    """Maximal runs of equal labels as (label, start, end), end exclusive; background dropped."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return []
    boundaries = np.r_[0, np.nonzero(np.diff(labels))[0] + 1, labels.size]
    background = set(background)
    return [(int(labels[start]), int(start), int(end))
            for start, end in zip(boundaries[:-1], boundaries[1:])
            if int(labels[start]) not in background]


def levenshtein(first: Sequence[int], second: Sequence[int]) -> int:
    """Edit distance (insert / delete / substitute, each cost 1) between two label sequences."""
    previous = list(range(len(second) + 1))
    for i, item in enumerate(first, start=1):
        current = [i]
        for j, other in enumerate(second, start=1):
            current.append(min(previous[j] + 1, current[j - 1] + 1,
                               previous[j - 1] + (item != other)))
        previous = current
    return previous[-1]


def edit_score(pred: Sequence[int], true: Sequence[int], background: Iterable[int] = ()) -> float:
    """MS-TCN edit score as a fraction: 1 - lev(P, Y) / max(|P|, |Y|) over segment labels.

    1.0 when both have no segments.
    """
    background = tuple(background)
    pred_labels = [label for label, _, _ in segments(pred, background)]
    true_labels = [label for label, _, _ in segments(true, background)]
    longest = max(len(pred_labels), len(true_labels))
    return 1.0 if longest == 0 else 1.0 - levenshtein(pred_labels, true_labels) / longest


def segment_f1_counts(
    pred: Sequence[int], true: Sequence[int], iou_threshold: float, background: Iterable[int] = ()
) -> tuple[int, int, int]:
    """MS-TCN segmental matching: (tp, fp, fn) at an IoU threshold.

    Each predicted segment, in order, takes the true segment of the same label with the
    highest IoU (first on ties); it is a tp if that IoU >= threshold and that true segment is
    not already matched, else a fp. Unmatched true segments are fn.
    """
    background = tuple(background)
    pred_segments, true_segments = segments(pred, background), segments(true, background)
    matched = np.zeros(len(true_segments), bool)
    true_positives = false_positives = 0
    for label, start, end in pred_segments:
        ious = np.array([
            max(0, min(end, t_end) - max(start, t_start)) / (max(end, t_end) - min(start, t_start))
            if t_label == label else 0.0
            for t_label, t_start, t_end in true_segments
        ])
        best = int(np.argmax(ious)) if ious.size else -1
        if best >= 0 and ious[best] >= iou_threshold and not matched[best]:
            true_positives += 1
            matched[best] = True
        else:
            false_positives += 1
    return true_positives, false_positives, int(len(true_segments) - matched.sum())


def f1_from_counts(true_positives: int, false_positives: int, false_negatives: int) -> float:
    """F1 = 2PR / (P + R) as a fraction; 0 where undefined."""
    precision = true_positives / max(true_positives + false_positives, 1)
    recall = true_positives / max(true_positives + false_negatives, 1)
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def phase_confusion(episodes: Sequence[EpisodePredictions | Mapping[str, Any]], num_phases: int) -> np.ndarray:
    """int64 [K, K] counts of labelled steps, row = true phase, column = predicted phase (pooled
    over ``episodes``; K = ``num_phases``). Its diagonal over its sum is ``phase_accuracy``."""
    episodes = [as_episode(episode) for episode in episodes]
    counts = np.zeros((num_phases, num_phases), np.int64)
    for e in episodes:
        true, pred = e.true_phase[e.label_mask], e.pred_phase[e.label_mask]
        if true.size and (min(true.min(), pred.min()) < 0 or max(true.max(), pred.max()) >= num_phases):
            raise ValueError(f"episode {e.episode_id!r}: phase indices outside [0, {num_phases})")
        np.add.at(counts, (true, pred), 1)
    return counts


# Steps at most this far from a true phase change (the change between steps i and i + 1 is at
# i + 0.5) count as "near a boundary" in ``phase_accuracy_by_part``: the 3 steps on either side.
BOUNDARY_STEPS = 2.5
ACCURACY_PARTS = ("nominal", "failure_before_onset", "failure_from_onset", "near_boundary", "away_from_boundary")


def phase_accuracy_by_part(episodes: Sequence[EpisodePredictions | Mapping[str, Any]],
                           boundary_steps: float = BOUNDARY_STEPS) -> dict[str, dict[str, float]]:
    """Phase accuracy (percent) and labelled-step count of each part in ``ACCURACY_PARTS``.

    A failure episode's onset is ``failure_onset``. A labelled step is near a boundary when it
    is within ``boundary_steps`` of a change of the true phase between adjacent labelled steps
    (the change between the i-th and (i + 1)-th labelled step sits at i + 0.5); an episode with
    one phase throughout has no boundary. A part without steps has accuracy NaN (no warning).
    Returns ``{part: {"phase_accuracy": %, "num_steps": n}}``.
    """
    correct = dict.fromkeys(ACCURACY_PARTS, 0)
    count = dict.fromkeys(ACCURACY_PARTS, 0)
    for e in (as_episode(episode) for episode in episodes):
        labelled = np.flatnonzero(e.label_mask)
        true, right = e.true_phase[labelled], e.true_phase[labelled] == e.pred_phase[labelled]
        onset = failure_onset(e.true_fail, e.label_mask)
        changes = np.flatnonzero(np.diff(true) != 0) + 0.5
        near = (np.min(np.abs(np.arange(true.size)[:, None] - changes[None, :]), axis=1) <= boundary_steps
                if changes.size else np.zeros(true.size, bool))
        parts = {"near_boundary": near, "away_from_boundary": ~near}
        if onset is None:
            parts["nominal"] = np.ones(true.size, bool)
        else:
            parts["failure_before_onset"] = labelled < onset
            parts["failure_from_onset"] = labelled >= onset
        for part, selected in parts.items():
            correct[part] += int(right[selected].sum())
            count[part] += int(selected.sum())
    return {part: {"phase_accuracy": 100.0 * correct[part] / count[part] if count[part] else float("nan"),
                   "num_steps": count[part]} for part in ACCURACY_PARTS}


# ----------------------------------------------------------------------------- temporal


def spurious_switch_counts(
    true_phase: np.ndarray, pred_phase: np.ndarray, label_mask: np.ndarray
) -> tuple[int, int]:
    """(switches, pairs): pairs = adjacent steps, both labelled, with unchanged true phase;
    switches = those pairs where the predicted phase changes."""
    true_phase, pred_phase = np.asarray(true_phase), np.asarray(pred_phase)
    label_mask = np.asarray(label_mask, bool)
    pairs = label_mask[1:] & label_mask[:-1] & (true_phase[1:] == true_phase[:-1])
    switches = pairs & (pred_phase[1:] != pred_phase[:-1])
    return int(switches.sum()), int(pairs.sum())


def alarm_onsets(alarms: np.ndarray) -> np.ndarray:
    """Indices where the alarm rises: t with alarms[t] and (t == 0 or not alarms[t-1]). alarms: bool [T]."""
    alarms = np.asarray(alarms, bool)
    return np.nonzero(alarms & ~np.r_[False, alarms[:-1]])[0]


def failure_onset(true_fail: np.ndarray, label_mask: np.ndarray) -> int | None:
    """First labelled step with true_fail == 1, or None for an episode without failure."""
    hits = np.nonzero((np.asarray(true_fail) == 1) & np.asarray(label_mask, bool))[0]
    return int(hits[0]) if hits.size else None


def detection_delay(alarms: np.ndarray, onset: int) -> int | None:
    """Steps from ``onset`` to the first alarm at t >= onset; None if missed. alarms: bool [T]."""
    hits = np.nonzero(np.asarray(alarms, bool)[onset:])[0]
    return int(hits[0]) if hits.size else None


def failure_onset_profile(episodes: Sequence[EpisodePredictions | Mapping[str, Any]], *, before: int = ONSET_BEFORE,
                          after: int = ONSET_AFTER) -> dict[str, Any]:
    """How p_fail moves at a failure's onset, against the nominal episodes' largest p_fail.

    For each failure episode (onset = ``failure_onset``), the p_fail of steps onset - ``before``
    .. onset + ``after`` - 1 that exist in it; for each nominal episode its largest p_fail (what a
    threshold alarm must stay under). Returns:
      offsets                 [before + after] ints, the steps relative to the onset
      failure_mean, failure_q25, failure_q75   [before + after] p_fail over the failure episodes
                              that have that step (NaN where none has it)
      failure_count           [before + after] how many have it
      nominal_max             sorted largest p_fail of each nominal episode
      rises_after_onset       % of failure episodes whose largest p_fail in the ``after`` steps
                              from the onset exceeds their largest p_fail before it (NaN without
                              failure episodes; an onset at step 0 has nothing before: counted as a rise)
      above_nominal_median    % of failure episodes whose largest p_fail in those steps exceeds the
                              median of ``nominal_max`` (NaN without nominal or failure episodes)
    """
    if before < 0 or after < 1:
        raise ValueError(f"failure_onset_profile: need before >= 0 and after >= 1, got {before}, {after}")
    offsets = np.arange(-before, after)
    traces, peaks_after, peaks_before, nominal_max = [], [], [], []
    for e in (as_episode(episode) for episode in episodes):
        onset = failure_onset(e.true_fail, e.label_mask)
        if onset is None:
            if e.is_nominal:
                nominal_max.append(float(np.max(e.p_fail)))
            continue
        steps = onset + offsets
        present = (steps >= 0) & (steps < e.p_fail.size)
        traces.append(np.where(present, e.p_fail[np.clip(steps, 0, e.p_fail.size - 1)], np.nan))
        peaks_after.append(float(np.max(e.p_fail[onset:onset + after])))
        peaks_before.append(float(np.max(e.p_fail[:onset])) if onset else -np.inf)
    table = np.asarray(traces, float).reshape(-1, offsets.size)
    count = np.sum(~np.isnan(table), axis=0)

    def over_episodes(reduce):
        return np.array([reduce(column[~np.isnan(column)]) if n else np.nan for column, n in zip(table.T, count)])

    peaks_after = np.asarray(peaks_after)
    nominal_max = np.sort(np.asarray(nominal_max, float))
    num = peaks_after.size
    return {
        "offsets": offsets,
        "failure_mean": over_episodes(np.mean),
        "failure_q25": over_episodes(lambda x: np.quantile(x, 0.25)),
        "failure_q75": over_episodes(lambda x: np.quantile(x, 0.75)),
        "failure_count": count,
        "nominal_max": nominal_max,
        "rises_after_onset": 100.0 * float(np.mean(peaks_after > np.asarray(peaks_before))) if num else float("nan"),
        "above_nominal_median": (100.0 * float(np.mean(peaks_after > np.median(nominal_max)))
                                 if num and nominal_max.size else float("nan")),
    }


# ----------------------------------------------------------------------------- report


def _ratio(numerator: float, denominator: float, name: str, warn: bool = True) -> float:
    """numerator / denominator, or NaN (with a warning) when there is nothing to average."""
    if denominator == 0:
        if warn:
            logging.warning("metrics: %s is undefined (nothing to average); reporting NaN", name)
        return float("nan")
    return float(numerator) / float(denominator)


def _percent(numerator: float, denominator: float, name: str, warn: bool = True) -> float:
    return 100.0 * _ratio(numerator, denominator, name, warn)


def failure_detection(
    episodes: Sequence[EpisodePredictions], alarms: Sequence[np.ndarray], *, warn: bool = True
) -> dict[str, float]:
    """The failure-detection metrics of ``episodes`` under their alarm sequences.

    alarms: one bool [T] per episode, in the same order. Returns failure_detection_recall (%),
    failure_detection_delay (steps, over detected failure episodes),
    false_alarms_per_nominal_episode (rising edges per nominal episode), false_alarm_episode_rate
    (% of nominal episodes with any alarm), num_failure_episodes, num_nominal_episodes. NaN where
    there is nothing to average (a warning unless ``warn`` is False).
    """
    if len(alarms) != len(episodes):
        raise ValueError(f"failure_detection: {len(alarms)} alarm sequences for {len(episodes)} episodes")
    delays, num_failure_episodes, num_nominal, false_alarms, alarmed_nominal = [], 0, 0, 0, 0
    for episode, alarm in zip(episodes, alarms):
        alarm = np.asarray(alarm)
        if alarm.shape != episode.p_fail.shape or alarm.dtype != np.bool_:
            raise ValueError(f"episode {episode.episode_id!r}: alarms must be bool {episode.p_fail.shape}, got "
                             f"{alarm.dtype} {alarm.shape}")
        if episode.is_nominal:
            num_nominal += 1
            onsets = len(alarm_onsets(alarm))
            false_alarms += onsets
            alarmed_nominal += onsets > 0
        onset = failure_onset(episode.true_fail, episode.label_mask)
        if onset is None:
            continue
        num_failure_episodes += 1
        delay = detection_delay(alarm, onset)
        if delay is not None:
            delays.append(delay)
    return {
        "failure_detection_recall": _percent(len(delays), num_failure_episodes, "failure_detection_recall", warn),
        "failure_detection_delay": _ratio(sum(delays), len(delays), "failure_detection_delay", warn),
        "false_alarms_per_nominal_episode": _ratio(false_alarms, num_nominal, "false_alarms_per_nominal_episode",
                                                   warn),
        "false_alarm_episode_rate": _percent(alarmed_nominal, num_nominal, "false_alarm_episode_rate", warn),
        "num_failure_episodes": num_failure_episodes,
        "num_nominal_episodes": num_nominal,
    }


def compute_report(
    episodes: Sequence[EpisodePredictions | Mapping[str, Any]],
    threshold: float = 0.5,
    background_phases: Iterable[int] = (),
    alarms: Sequence[np.ndarray] | None = None,
) -> dict[str, float]:
    """All offline metrics over ``episodes`` (see the module docstring for the definitions).

    ``alarms``: one bool [T] alarm sequence per episode (``calibration.alarm_sequence`` at the
    run's operating point); None: ``p_fail >= threshold``.

    Returns a dict with phase_accuracy, phase_macro_recall, completion_ap, failure_ap,
    spurious_switch_rate, edit_score, f1@10, f1@25, f1@50 (percent), the failure-detection
    metrics of ``failure_detection`` and the counts num_episodes, num_labelled_steps.
    """
    episodes = [as_episode(episode) for episode in episodes]
    if not episodes:
        raise ValueError("compute_report: no episodes")
    if alarms is None:
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"compute_report: threshold must be in [0, 1], got {threshold}")
        alarms = [episode.p_fail >= threshold for episode in episodes]
    background_phases = tuple(background_phases)

    def pooled(name):
        return np.concatenate([getattr(e, name)[e.label_mask] for e in episodes])

    true_phase, pred_phase = pooled("true_phase"), pooled("pred_phase")
    report: dict[str, float] = {
        "num_episodes": len(episodes),
        "num_labelled_steps": int(true_phase.size),
        "phase_accuracy": _percent(np.sum(true_phase == pred_phase), true_phase.size,
                                   "phase_accuracy"),
    }
    present = np.unique(true_phase)
    report["phase_macro_recall"] = (
        100.0 * float(np.mean([np.mean(pred_phase[true_phase == c] == c) for c in present]))
        if present.size else _percent(0, 0, "phase_macro_recall"))
    for name, score_key, label_key in (("completion_ap", "p_comp", "true_comp"),
                                       ("failure_ap", "p_fail", "true_fail")):
        value = average_precision(pooled(score_key), pooled(label_key))
        if np.isnan(value):
            logging.warning("metrics: %s is undefined (no positive label); reporting NaN", name)
        report[name] = 100.0 * value

    switch_counts = np.array([spurious_switch_counts(e.true_phase, e.pred_phase, e.label_mask)
                              for e in episodes]).sum(0)
    report["spurious_switch_rate"] = _percent(switch_counts[0], switch_counts[1],
                                              "spurious_switch_rate")

    segmented = [(e.pred_phase[e.label_mask], e.true_phase[e.label_mask])
                 for e in episodes if e.label_mask.any()]
    report["edit_score"] = (
        100.0 * float(np.mean([edit_score(p, t, background_phases) for p, t in segmented]))
        if segmented else _percent(0, 0, "edit_score"))
    for iou in F1_THRESHOLDS:
        counts = np.zeros(3, np.int64)
        for pred, true in segmented:
            counts += segment_f1_counts(pred, true, iou, background_phases)
        report[f"f1@{round(iou * 100)}"] = 100.0 * f1_from_counts(*counts)

    report.update(failure_detection(episodes, alarms))
    return report
