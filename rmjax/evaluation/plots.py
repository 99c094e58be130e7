"""Timeline PNG of one evaluated episode (what the monitor said at every timestep), the
detection curve of a split (failure-detection recall vs false alarms per nominal episode), the
phase confusion matrix of a split, p_fail around the failures' onsets against the nominal
episodes' (``plot_onset_profile``) and the learning curves of a run (its ``metrics.jsonl``).

Three panels sharing the time axis: true vs predicted phase (step plots over the PHASES
labels), p_fail and p_comp with the alarm threshold and the true failure onset, and a strip of
camera frames (every camera stacked per column) at evenly spaced timesteps. Rendered with
matplotlib's Agg backend (no display needed), written to a file object opened through
``rmjax.paths`` (``etils.epath``), so an output directory may be a ``gs://`` URI.
"""

from __future__ import annotations

import os
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib import ticker  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from rmjax import metrics, paths  # noqa: E402
from rmjax.data.schema import PHASES  # noqa: E402
from rmjax.evaluation.runner import EpisodeResult  # noqa: E402

DPI = 100


def safe_filename(episode_id: str) -> str:
    """An episode id as a file name: anything outside ``[A-Za-z0-9._-]`` becomes ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", episode_id) or "episode"


def _save(fig, path: str | os.PathLike) -> str:
    """``fig`` as PNG at ``path`` (parents created), then closed; returns the path."""
    target = paths.as_path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    with target.open("wb") as f:
        fig.savefig(f, dpi=DPI, format="png")
    plt.close(fig)
    return os.fspath(path)


def _strip_image(strip: dict[int, np.ndarray]) -> np.ndarray | None:
    """uint8 [C * h, n * w, 3]: the strip's frames side by side, cameras stacked vertically."""
    if not strip:
        return None
    columns = [np.concatenate(list(strip[t]), axis=0) for t in sorted(strip)]  # each [C*h, w, 3]
    return np.concatenate(columns, axis=1)


def plot_timeline(result: EpisodeResult, path: str, *, threshold: float = 0.5, cameras=()) -> str:
    """Writes the timeline PNG of ``result`` to ``path``; returns the path. ``cameras``: the
    strip's camera names, top to bottom (for its title)."""
    e = result.predictions
    steps = np.arange(result.num_steps)
    strip = _strip_image(result.strip)
    fig, axes = plt.subplots(3 if strip is not None else 2, 1, figsize=(10, 7.5 if strip is not None else 5),
                             gridspec_kw={"height_ratios": [1.2, 1.0, 1.1][: 3 if strip is not None else 2]})
    phase_axis, prob_axis = axes[0], axes[1]

    true_phase = np.where(e.label_mask, e.true_phase, np.nan)
    phase_axis.step(steps, true_phase, where="post", color="black", linewidth=2.5, alpha=0.6, label="true")
    phase_axis.step(steps, e.pred_phase, where="post", color="tab:red", linewidth=1.2, label="predicted")
    phase_axis.set_yticks(range(len(PHASES)), PHASES)
    phase_axis.set_ylim(-0.5, len(PHASES) - 0.5)
    phase_axis.set_ylabel("phase")
    accuracy = 100.0 * np.mean(e.pred_phase[e.label_mask] == e.true_phase[e.label_mask]) if e.label_mask.any() \
        else float("nan")
    phase_axis.set_title(f"{result.episode_id}  ({'nominal' if e.is_nominal else 'failure'}, "
                         f"phase accuracy {accuracy:.1f}%)\n{result.instruction}", fontsize=9)
    phase_axis.legend(loc="upper left", fontsize=8)

    prob_axis.plot(steps, e.p_fail, color="tab:red", label="p_fail")
    prob_axis.plot(steps, e.p_comp, color="tab:green", label="p_comp")
    prob_axis.step(steps, np.where(e.label_mask, e.true_fail, np.nan), where="post", color="tab:red",
                   linestyle=":", alpha=0.6, label="true failure")
    prob_axis.step(steps, np.where(e.label_mask, e.true_comp, np.nan), where="post", color="tab:green",
                   linestyle=":", alpha=0.6, label="true completion")
    prob_axis.axhline(threshold, color="grey", linestyle="--", linewidth=1, label=f"threshold {threshold:g}")
    onset = metrics.failure_onset(e.true_fail, e.label_mask)
    if onset is not None:
        prob_axis.axvline(onset, color="black", linestyle="-.", linewidth=1, label=f"failure onset t={onset}")
    prob_axis.set_ylim(-0.05, 1.05)
    prob_axis.set_ylabel("probability")
    prob_axis.legend(loc="upper left", fontsize=7, ncol=3)
    for axis in (phase_axis, prob_axis):
        axis.set_xlim(0, max(result.num_steps - 1, 1))
        axis.grid(alpha=0.3)
    prob_axis.set_xlabel("timestep t")

    if strip is not None:
        frame_axis = axes[2]
        frame_axis.imshow(strip)
        width = strip.shape[1] / len(result.strip)
        frame_axis.set_xticks((np.arange(len(result.strip)) + 0.5) * width, [f"t={t}" for t in sorted(result.strip)],
                              fontsize=8)
        frame_axis.set_yticks([])
        frame_axis.set_title(f"camera frames (top to bottom: {', '.join(cameras) or 'cameras in dataset order'})",
                             fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_timelines(results, out_dir: str | os.PathLike, *, threshold: float = 0.5, cameras=()) -> list[str]:
    """One ``<out_dir>/<episode id>.png`` per episode; returns the paths."""
    return [plot_timeline(result, str(paths.as_path(out_dir) / (safe_filename(result.episode_id) + ".png")),
                          threshold=threshold, cameras=cameras)
            for result in tqdm(list(results), desc="timelines", unit="plot")]


def plot_detection_curve(curve, at_point, operating_point, path: str) -> str:
    """Writes the recall vs false-alarms PNG of ``curve`` (``calibration.detection_curve`` at the
    operating point's k and n) to ``path``, with the point's own metrics ``at_point``
    (``failure_detection_recall``, ``false_alarms_per_nominal_episode``) marked and its
    false-alarm budget (``target_false_alarms_per_episode``, if any) as a vertical line."""
    fig, axis = plt.subplots(figsize=(6, 4.5))
    axis.plot(curve["false_alarms_per_nominal_episode"], curve["failure_detection_recall"], color="tab:blue",
              marker=".", markersize=3, label=f"threshold sweep, {operating_point['k']} of {operating_point['n']} steps")
    recall, false_alarms = at_point["failure_detection_recall"], at_point["false_alarms_per_nominal_episode"]
    if np.isfinite(recall) and np.isfinite(false_alarms):
        axis.plot([false_alarms], [recall], marker="*", markersize=14, color="tab:red", linestyle="none",
                  label=f"operating point: threshold {operating_point['threshold']:.3f} "
                        f"({operating_point.get('chosen_on', '?')})")
    budget = operating_point.get("target_false_alarms_per_episode")
    if budget is not None:
        axis.axvline(budget, color="grey", linestyle="--", linewidth=1, label=f"budget {budget:g} per episode")
    axis.set_xlabel("false alarms per nominal episode")
    axis.set_ylabel("failure-detection recall (%)")
    axis.set_ylim(-2, 102)
    axis.set_xlim(left=-0.02 * max(1.0, float(np.nanmax(curve["false_alarms_per_nominal_episode"]))))
    axis.grid(alpha=0.3)
    axis.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_confusion(counts, labels, path: str, *, title: str = "") -> str:
    """Writes the phase confusion matrix ``counts [K, K]`` (row = true, column = predicted;
    ``metrics.phase_confusion``) to ``path``: colour = share of the true phase's steps, text = the
    count; phases that never occur in either role are left out."""
    counts = np.asarray(counts, np.int64)
    if counts.ndim != 2 or counts.shape[0] != counts.shape[1] or counts.shape[0] != len(labels):
        raise ValueError(f"plot_confusion: counts must be [K, K] with K = {len(labels)} labels, got {counts.shape}")
    keep = np.flatnonzero((counts.sum(0) + counts.sum(1)) > 0)
    counts = counts[np.ix_(keep, keep)]
    shares = counts / np.maximum(counts.sum(1, keepdims=True), 1)
    names = [labels[i] for i in keep]
    fig, axis = plt.subplots(figsize=(1.0 + 0.9 * len(names), 0.8 + 0.8 * len(names)))
    axis.imshow(shares, cmap="Blues", vmin=0.0, vmax=1.0)
    for (row, column), count in np.ndenumerate(counts):
        axis.text(column, row, str(count), ha="center", va="center", fontsize=8,
                  color="white" if shares[row, column] > 0.5 else "black")
    axis.set_xticks(range(len(names)), names, rotation=45, ha="right")
    axis.set_yticks(range(len(names)), [f"{name} ({counts[i].sum()})" for i, name in enumerate(names)])
    axis.set_xlabel("predicted phase")
    axis.set_ylabel("true phase (labelled steps)")
    accuracy = 100.0 * np.trace(counts) / max(counts.sum(), 1)
    axis.set_title(f"{title}  phase accuracy {accuracy:.2f}%".strip(), fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_onset_profile(profiles, path: str, *, title: str = "") -> str:
    """Writes p_fail around a failure's onset (``metrics.failure_onset_profile``) to ``path``:
    per entry of ``profiles`` ({label: profile}, e.g. one per split) the mean over the failure
    episodes with their inter-quartile band against the steps from the onset, and the median and
    90th percentile of the nominal episodes' largest p_fail as horizontal lines of the same
    colour (a threshold alarm must stay above those to keep nominal runs quiet)."""
    fig, axis = plt.subplots(figsize=(7, 4.5))
    for index, (label, profile) in enumerate(profiles.items()):
        color = f"C{index}"
        offsets = np.asarray(profile["offsets"])
        axis.plot(offsets, profile["failure_mean"], color=color, marker=".",
                  label=f"{label}: failure episodes, mean ({int(np.max(profile['failure_count']))})")
        axis.fill_between(offsets, profile["failure_q25"], profile["failure_q75"], color=color, alpha=0.15)
        nominal = np.asarray(profile["nominal_max"])
        if nominal.size:
            for quantile, style in ((0.5, ":"), (0.9, "--")):
                axis.axhline(float(np.quantile(nominal, quantile)), color=color, linestyle=style, linewidth=1,
                             label=f"{label}: nominal episodes' largest p_fail, {int(quantile * 100)}th pct")
    axis.axvline(0, color="grey", linewidth=1)
    axis.xaxis.set_major_locator(ticker.MaxNLocator(integer=True))
    axis.set_xlabel("steps from the failure onset")
    axis.set_ylabel("p_fail")
    axis.set_ylim(-0.02, 1.02)
    axis.grid(alpha=0.3)
    axis.legend(loc="upper left", fontsize=7)
    axis.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


LOSS_SUMS = ("loss", "loss_sup")  # weighted sums of the terms plotted beside them
HELD_OUT_PREFIXES = ("val_", "eval_")  # held-out metrics of stage 2 / stage 1 in metrics.jsonl


def _moving_average(values: np.ndarray, width: int) -> np.ndarray:
    width = max(1, min(width, len(values)))
    return np.convolve(values, np.ones(width) / width, mode="valid")


def plot_learning_curves(records, path: str, *, title: str = "", smooth: int = 4) -> str:
    """Writes the learning curves of a run's ``metrics.jsonl`` records (dicts with ``step``) to
    ``path``: every ``loss_*`` term of training but the sums (``LOSS_SUMS``; moving average over
    ``smooth`` records, raw in light), its held-out twin (``val_`` in stage 2, ``eval_`` in stage 1)
    as markers; below, the held-out ``*accuracy`` and the training phase accuracy
    (``phase_correct / phase_count``) where the records have them."""
    records = [r for r in records if "step" in r]
    loss_keys = sorted({key for r in records for key in r if key.startswith("loss_") and key not in LOSS_SUMS})
    accuracy_keys = sorted({key for r in records for key in r
                            if key.startswith(HELD_OUT_PREFIXES) and key.endswith("accuracy")})
    train_accuracy = [(r["step"], r["phase_correct"] / r["phase_count"]) for r in records
                      if "phase_correct" in r and r.get("phase_count")]
    if not loss_keys and not accuracy_keys:
        raise ValueError("plot_learning_curves: the records hold no loss_* term or accuracy (not a metrics.jsonl?)")
    panels = 2 if accuracy_keys or train_accuracy else 1
    fig, axes = plt.subplots(panels, 1, figsize=(8, 3.2 * panels), sharex=True, squeeze=False)
    loss_axis = axes[0, 0]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for index, key in enumerate(loss_keys):
        colour = colours[index % len(colours)]
        points = [(r["step"], r[key]) for r in records if r.get(key) is not None]
        if points:
            steps, values = map(np.asarray, zip(*points))
            loss_axis.plot(steps, values, color=colour, alpha=0.2, linewidth=0.8)
            smoothed = _moving_average(values, smooth)
            loss_axis.plot(steps[len(steps) - len(smoothed):], smoothed, color=colour, label=key)
        for prefix in HELD_OUT_PREFIXES:
            held_out = [(r["step"], r[prefix + key]) for r in records if r.get(prefix + key) is not None]
            if held_out:
                loss_axis.plot(*zip(*held_out), color=colour, marker="o", linestyle="--", label=prefix + key)
    loss_axis.set_yscale("log")
    loss_axis.set_ylabel("loss")
    loss_axis.grid(alpha=0.3)
    loss_axis.legend(loc="best", fontsize=7, ncol=2)
    loss_axis.set_title(title, fontsize=9)
    if panels == 2:
        accuracy_axis = axes[1, 0]
        if train_accuracy:
            steps, values = map(np.asarray, zip(*train_accuracy))
            smoothed = _moving_average(values, smooth)
            accuracy_axis.plot(steps[len(steps) - len(smoothed):], 100.0 * smoothed, color="grey",
                               label="training phase accuracy (moving average)")
        for index, key in enumerate(accuracy_keys):
            held_out = [(r["step"], 100.0 * r[key]) for r in records if r.get(key) is not None]
            accuracy_axis.plot(*zip(*held_out), marker="o", color=colours[index % len(colours)], label=key)
        accuracy_axis.set_ylabel("accuracy (%)")
        accuracy_axis.grid(alpha=0.3)
        accuracy_axis.legend(loc="best", fontsize=7)
    axes[-1, 0].set_xlabel("step")
    fig.tight_layout()
    return _save(fig, path)
