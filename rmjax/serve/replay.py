"""Replaying a recorded episode (RLDS or video files) through a streaming monitor.

``read_rlds_episode(dataset_dir, split, index, cameras)`` and ``read_videos({camera: path})``
give a ``RecordedEpisode`` (frames ``{camera: uint8 [T, h, w, 3]}``, labels when the dataset
has them); ``replay_episode(monitor, episode)`` feeds it frame by frame and returns the
evaluator's ``EpisodeResult`` (so ``rmjax.evaluation.plots`` / ``report`` write its timeline
and CSV) plus the per-step latencies. Frames of another size are resized to the bundle's with
``tf.image.resize(antialias=True)``, as the training pipeline resizes them.
"""

from __future__ import annotations

import dataclasses
import logging
import re

import numpy as np
import tensorflow as tf
from tqdm import tqdm

from rmjax import metrics
from rmjax.data import schema
from rmjax.data.config import spec_or_none
from rmjax.data.reader import EpisodeSource, parse_spec, resolve_spec
from rmjax.evaluation.runner import EpisodeResult, strip_timesteps

EPISODE_PATTERN = re.compile(r"^(?P<dir>.+?)(?::(?P<split>[A-Za-z0-9_\-]+)(?:\[(?P<index>\d+)\])?)?$")


@dataclasses.dataclass
class RecordedEpisode:
    """``frames``: camera -> uint8 [T, h, w, 3]; ``labels``: phase/failure/completion/label_mask [T] or None."""

    episode_id: str
    instruction: str
    frames: dict[str, np.ndarray]
    labels: dict[str, np.ndarray] | None = None

    @property
    def num_steps(self) -> int:
        return int(next(iter(self.frames.values())).shape[0])


def parse_episode_arg(text: str) -> tuple[str, str, int]:
    """``RLDS_DIR[:split[index]]`` -> ``(dir, split, index)`` (defaults: split ``test``, index 0)."""
    match = EPISODE_PATTERN.match(text)
    if not match:
        raise ValueError(f"--episode {text!r}: expected RLDS_DIR[:split[index]], e.g. /data/monitor/1.0.0:test[3]")
    return match["dir"], match["split"] or "test", int(match["index"] or 0)


def read_rlds_episode(dataset_dir: str, split: str, index: int, cameras, spec=None) -> RecordedEpisode:
    """Episode ``index`` of ``split`` of an RLDS dataset: the rmjax layout (``data_pipelines.rlds_writer``),
    or another through ``spec`` (a ``DatasetSpec``, its dict or JSON path, mapping ``cameras``)."""
    source = EpisodeSource(dataset_dir, split)
    if not 0 <= index < len(source):
        raise IndexError(f"{dataset_dir} split {split!r} has {len(source)} episodes; index {index} is out of range")
    spec = resolve_spec(spec_or_none(spec, "--spec"), tuple(cameras), source)
    missing = sorted(set(cameras) - set(spec.image_keys))
    if missing:
        raise ValueError(f"the dataset spec maps the cameras {sorted(spec.image_keys)}, not the bundle's {missing}")
    parsed = tf.io.parse_single_example(source.read(index), parse_spec(spec, source.example_spec, tuple(cameras)))
    frames = {camera: np.stack([tf.io.decode_image(image, channels=3, expand_animations=False).numpy()
                                for image in parsed[spec.image_keys[camera]].numpy()]) for camera in cameras}
    labels = None
    if spec.labelled:
        labels = {name: parsed[key].numpy() for name, key in spec.label_keys.items()}
    text = lambda key, default: parsed[key].numpy() if key in parsed else default  # noqa: E731
    instruction = text(spec.instruction_key, spec.instruction or "")
    instruction = instruction[0] if isinstance(instruction, np.ndarray) and instruction.ndim else instruction
    episode_id = text(spec.episode_id_key, f"{split}_{index}")
    decode = lambda value: value.decode("utf-8") if isinstance(value, bytes) else str(value)  # noqa: E731
    return RecordedEpisode(decode(episode_id), decode(instruction), frames, labels)


def read_videos(paths: dict[str, str], instruction: str, episode_id: str = "video") -> RecordedEpisode:
    """One video file per camera (RGB frames via OpenCV); cut to the shortest video."""
    import cv2  # lazy: OpenCV is only needed to read video files

    frames = {}
    for camera, path in paths.items():
        capture = cv2.VideoCapture(path)
        if not capture.isOpened():
            raise FileNotFoundError(f"camera {camera!r}: cannot open video {path}")
        decoded = []
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            decoded.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        capture.release()
        if not decoded:
            raise ValueError(f"camera {camera!r}: video {path} has no readable frame")
        frames[camera] = np.stack(decoded)
    lengths = {camera: len(value) for camera, value in frames.items()}
    shortest = min(lengths.values())
    if len(set(lengths.values())) > 1:
        logging.warning("videos have different lengths %s: replaying the first %d frames", lengths, shortest)
    return RecordedEpisode(episode_id, instruction, {camera: value[:shortest] for camera, value in frames.items()})


def resize_frames(frames: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """uint8 ``[T, h0, w0, 3]`` -> ``[T, h, w, 3]`` as the training pipeline resizes (unchanged if equal)."""
    if tuple(frames.shape[1:3]) == tuple(image_hw):
        return frames
    resized = tf.image.resize(frames, image_hw, antialias=True)
    return tf.cast(tf.round(tf.clip_by_value(resized, 0, 255)), tf.uint8).numpy()


def replay_episode(monitor, episode: RecordedEpisode, *, progress: bool = True):
    """Streams ``episode`` through ``monitor`` (reset with its instruction).

    Returns ``(EpisodeResult, latencies_ms [T])``; without labels the truth columns are 0 and
    ``label_mask`` is False everywhere.
    """
    bundle = monitor.bundle
    frames = {camera: resize_frames(episode.frames[camera], bundle.image_hw) for camera in bundle.cameras
              if camera in episode.frames}
    missing = sorted(set(bundle.cameras) - set(frames))
    if missing:
        raise KeyError(f"episode {episode.episode_id!r} has no frames for cameras {missing} "
                       f"(it has {sorted(episode.frames)}; the bundle needs {list(bundle.cameras)})")
    monitor.reset(episode.instruction or "")
    outputs = []
    for t in tqdm(range(episode.num_steps), desc=f"replay {episode.episode_id}", unit="frame", disable=not progress):
        outputs.append(monitor.step({camera: frames[camera][t] for camera in bundle.cameras}))
    phase_probs = np.asarray([out["phase_probs"] for out in outputs], np.float32)
    num_steps = episode.num_steps
    labels = episode.labels or {}
    label = lambda name: np.asarray(labels.get(name, np.zeros(num_steps)), np.int64)  # noqa: E731
    label_mask = np.asarray(labels.get(schema.LABEL_MASK_KEY, np.zeros(num_steps, bool)), bool)
    failure = label("failure")
    predictions = metrics.EpisodePredictions(
        true_phase=label("phase"), pred_phase=np.argmax(phase_probs, axis=-1).astype(np.int64),
        p_fail=np.asarray([out["p_fail"] for out in outputs], np.float64), true_fail=failure,
        p_comp=np.asarray([out["p_comp"] for out in outputs], np.float64), true_comp=label("completion"),
        label_mask=label_mask, is_nominal=not np.any(failure[label_mask] == 1), episode_id=episode.episode_id,
        instruction=episode.instruction)
    strip = {int(t): np.stack([frames[camera][t] for camera in bundle.cameras]) for t in strip_timesteps(num_steps)}
    result = EpisodeResult(episode.episode_id, episode.instruction, predictions, phase_probs, strip)
    return result, np.asarray([out["latency_ms"] for out in outputs])
