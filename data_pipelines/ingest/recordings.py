"""Converts a user's robot recordings into an rmjax RLDS dataset.

Layout of ``--src`` (one sub-directory per episode; sorted by name)::

  SRC/<episode>/
    <camera>.mp4        one video per camera (any container OpenCV reads: .mp4 .avi .mkv .mov)
    trajectory.npz      state [T, S], action [T, A] (float), timestamps [T] (seconds, any origin)
    annotations.json    optional monitoring labels as time intervals (see ``annotations``)
    meta.json           optional {"instruction", "task", "success", "failure_type", "action_repeat"}

Each step ``i`` takes, per camera, the last video frame at or before ``timestamps[i]``
(frame times from the container, relative to the first frame; timestamps are made relative to
the first step), so cameras and the robot log may run at different rates. Frames are converted
BGR -> RGB and resized to ``--image-size`` (area interpolation). The dataset is labelled when
every episode has ``annotations.json``. The cameras are ``--cameras``, else every camera any
episode has a video of; an episode without one of them is an error naming the episode and the
camera (``--skip-bad-episodes`` leaves it out instead). ``ingest_report.json`` in the dataset
directory lists the cameras, the episodes written and the episodes skipped, with the reason.

  python -m data_pipelines.ingest.recordings --src DIR --out DIR --name my_robot \
      --instruction "put the cup on the plate" [--cameras front,wrist] [--image-size 128] \
      [--split train] [--val-fraction 0.1] [--skip-bad-episodes]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from collections.abc import Iterator, Sequence

import cv2
import numpy as np

from data_pipelines.ingest.annotations import labels_from_annotations, load_annotations
from data_pipelines.rlds_writer import write_rlds_dataset
from rmjax.data import schema
from rmjax.data.validation import EpisodeError, image_hw, validate_episode

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mkv", ".mov")
TRAJECTORY_FILE = "trajectory.npz"
ANNOTATION_FILE = "annotations.json"
META_FILE = "meta.json"
REPORT_FILE = "ingest_report.json"
TRAJECTORY_KEYS = ("state", "action", "timestamps")


def find_cameras(episode_dir: str) -> list[str]:
    """Camera names = the video files' stems, sorted."""
    return sorted(os.path.splitext(name)[0] for name in os.listdir(episode_dir)
                  if name.lower().endswith(VIDEO_EXTENSIONS))


def _video_path(episode_dir: str, camera: str) -> str | None:
    for extension in VIDEO_EXTENSIONS:
        path = os.path.join(episode_dir, camera + extension)
        if os.path.exists(path):
            return path
    return None


def read_video(path: str, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """All frames of a video, RGB uint8 ``[N, h, w, 3]`` resized to ``size``, and their times ``[N]`` (s)."""
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
        raise OSError(f"OpenCV cannot open {path}")
    fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
    frames, times = [], []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        times.append(capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
        if frame.shape[:2] != size:
            frame = cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA)
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    capture.release()
    times = np.asarray(times, np.float64)
    if len(times) > 1 and not (np.diff(times) > 0).all():  # container without usable timestamps
        if fps <= 0:
            raise OSError(f"{path}: neither frame timestamps nor a frame rate")
        times = np.arange(len(times)) / fps
    times = times - (times[0] if len(times) else 0.0)
    return (np.stack(frames) if frames else np.zeros((0, *size, 3), np.uint8)), times


def align_frames(frame_times: np.ndarray, step_times: np.ndarray, episode_id: str, field: str) -> np.ndarray:
    """Index of the last frame at or before each step time (``int [T]``).

    Raises EpisodeError when the video starts after the first step or ends more than one
    frame interval before the last step.
    """
    if len(frame_times) == 0:
        raise EpisodeError(episode_id, field, "the video has no frames")
    interval = float(np.median(np.diff(frame_times))) if len(frame_times) > 1 else 0.0
    if step_times[-1] > frame_times[-1] + interval + 1e-6:
        raise EpisodeError(episode_id, field, f"the video ends at {frame_times[-1]:.3f} s, before the last step at "
                           f"{step_times[-1]:.3f} s")
    # A small tolerance absorbs float rounding of container timestamps.
    return np.clip(np.searchsorted(frame_times, step_times + 1e-6, side="right") - 1, 0, len(frame_times) - 1)


def load_recording(episode_dir: str, *, cameras: Sequence[str], image_size, instruction: str | None = None,
                   episode_id: str | None = None) -> schema.Episode:
    """One recording directory -> an (unvalidated) ``schema.Episode``; errors name the file."""
    episode_id = episode_id or os.path.basename(os.path.normpath(episode_dir))
    size = image_hw(image_size)
    trajectory_path = os.path.join(episode_dir, TRAJECTORY_FILE)
    if not os.path.exists(trajectory_path):
        raise EpisodeError(episode_id, TRAJECTORY_FILE, f"{trajectory_path} does not exist")
    with np.load(trajectory_path, allow_pickle=False) as trajectory:
        missing = [key for key in TRAJECTORY_KEYS if key not in trajectory]
        if missing:
            raise EpisodeError(episode_id, TRAJECTORY_FILE, f"lacks arrays {missing} (has {sorted(trajectory)})")
        state, action = trajectory["state"], trajectory["action"]
        timestamps = np.asarray(trajectory["timestamps"], np.float64)
    if timestamps.ndim != 1 or len(timestamps) != len(action) or len(timestamps) == 0:
        raise EpisodeError(episode_id, f"{TRAJECTORY_FILE}:timestamps", f"has shape {timestamps.shape}, expected "
                           f"({len(action)},) like action")
    timestamps = timestamps - timestamps[0]
    meta = {}
    meta_path = os.path.join(episode_dir, META_FILE)
    if os.path.exists(meta_path):
        with open(meta_path) as f:
            meta = json.load(f)
    images = {}
    for camera in cameras:
        path = _video_path(episode_dir, camera)
        if path is None:
            raise EpisodeError(episode_id, f"steps/observation/{schema.image_key(camera)}",
                               f"no video {camera}{{{','.join(VIDEO_EXTENSIONS)}}} in {episode_dir}")
        frames, frame_times = read_video(path, size)
        images[camera] = frames[align_frames(frame_times, timestamps, episode_id, os.path.basename(path))]
    labels = {}
    annotation_path = os.path.join(episode_dir, ANNOTATION_FILE)
    if os.path.exists(annotation_path):
        labels = labels_from_annotations(load_annotations(annotation_path), timestamps, episode_id)
    return schema.Episode(
        episode_id=episode_id,
        task=meta.get("task") or meta.get("instruction") or instruction or "",
        instruction=meta.get("instruction") or instruction or "",
        images=images,
        state=state,
        action=action,
        reward=np.zeros(len(action), np.float32),
        seed=0,
        failure_type=meta.get("failure_type", "none"),
        action_repeat=int(meta.get("action_repeat", 1)),
        success=bool(meta.get("success", bool(labels) and bool(labels["completion"][-1]))),
        timestamps=timestamps,
        **labels,
    )


def episode_dirs(src: str) -> list[str]:
    """The episode sub-directories of ``src`` (sorted); ``src`` itself if it is one episode."""
    if os.path.exists(os.path.join(src, TRAJECTORY_FILE)):
        return [src]
    dirs = sorted(os.path.join(src, name) for name in os.listdir(src) if os.path.isdir(os.path.join(src, name)))
    if not dirs:
        raise FileNotFoundError(f"{src} holds no episode directories (each with {TRAJECTORY_FILE})")
    return dirs


def ingest(src: str, out: str, *, name: str, cameras: Sequence[str] | None = None, image_size=128,
           instruction: str | None = None, split: str = "train", val_fraction: float = 0.0,
           skip_bad_episodes: bool = False, overwrite: bool = False) -> str:
    """Converts every recording under ``src`` into one RLDS dataset; returns its directory.

    ``cameras`` defaults to the union of the episodes' cameras. ``val_fraction`` > 0 writes the
    last ``ceil(fraction * N)`` episodes (sorted order) as a ``val`` split. With
    ``skip_bad_episodes``, recordings that lack a camera, fail to load or fail to validate are
    logged, listed in ``REPORT_FILE`` and left out instead of raising.
    """
    dirs = episode_dirs(src)
    found = {episode_dir: find_cameras(episode_dir) for episode_dir in dirs}
    chosen = "--cameras" if cameras else "every camera with a video in some episode"
    cameras = list(cameras) if cameras else sorted(set().union(*found.values()))
    if not cameras:
        raise FileNotFoundError(f"no episode under {src} has videos ({', '.join(VIDEO_EXTENSIONS)})")
    skipped = []
    for episode_dir in list(dirs):
        missing = [camera for camera in cameras if camera not in found[episode_dir]]
        if missing:
            error = EpisodeError(
                os.path.basename(os.path.normpath(episode_dir)), f"steps/observation/{schema.image_key(missing[0])}",
                f"{episode_dir} has no video of camera(s) {missing}; the cameras are {cameras} ({chosen}): "
                "pass --cameras to choose others, or --skip-bad-episodes to leave this episode out")
            if not skip_bad_episodes:
                raise error
            skipped.append((episode_dir, str(error)))
            logging.warning("skipped %s: %s", episode_dir, error)
            dirs.remove(episode_dir)
    if not dirs:
        raise EpisodeError(os.path.basename(os.path.normpath(src)), "cameras",
                           f"every episode under {src} was skipped: {skipped[0][1]}")
    labelled = all(os.path.exists(os.path.join(d, ANNOTATION_FILE)) for d in dirs)
    if not labelled and any(os.path.exists(os.path.join(d, ANNOTATION_FILE)) for d in dirs):
        logging.warning("only some recordings have %s: writing an unlabelled dataset", ANNOTATION_FILE)
    with np.load(os.path.join(dirs[0], TRAJECTORY_FILE), allow_pickle=False) as first:
        state_dim, action_dim = first["state"].shape[-1], first["action"].shape[-1]
    written = []

    def episodes(selected: Sequence[str]) -> Iterator[schema.Episode]:
        for episode_dir in selected:
            try:
                episode = load_recording(episode_dir, cameras=cameras, image_size=image_size, instruction=instruction)
                yield validate_episode(episode, cameras=cameras, image_size=image_size, state_dim=state_dim,
                                       action_dim=action_dim, labelled=labelled)
                written.append(episode.episode_id)
            except (EpisodeError, OSError) as error:
                if not skip_bad_episodes:
                    raise
                skipped.append((episode_dir, str(error)))
                logging.warning("skipped %s: %s", episode_dir, error)

    num_val = int(np.ceil(val_fraction * len(dirs))) if val_fraction > 0 else 0
    if num_val:
        splits = {split: episodes(dirs[:-num_val]), "val": episodes(dirs[-num_val:])}
    else:
        splits = {split: episodes(dirs)}
    path = write_rlds_dataset(out, splits=splits, name=name, cameras=cameras, image_size=image_size,
                              state_dim=state_dim, action_dim=action_dim, labelled=labelled, overwrite=overwrite,
                              description=f"rmjax ingest of recordings in {src}")
    with open(os.path.join(path, REPORT_FILE), "w") as f:
        json.dump({"src": src, "cameras": cameras, "episodes": written,
                   "skipped": [{"directory": d, "error": error} for d, error in skipped]}, f, indent=1)
    logging.info("ingested %d recordings into %s (%d skipped, listed in %s)", len(written), path, len(skipped),
                 REPORT_FILE)
    return path


def main(argv: Sequence[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--src", required=True, help="directory of recordings (one sub-directory per episode)")
    parser.add_argument("--out", required=True, help="output parent directory")
    parser.add_argument("--name", default="recordings", help="dataset name")
    parser.add_argument("--cameras", default="", help="comma-separated cameras (default: every camera with a "
                        "video in some episode)")
    parser.add_argument("--image-size", type=int, nargs="+", default=[128], help="H [W]")
    parser.add_argument("--instruction", default=None, help="instruction for episodes without meta.json")
    parser.add_argument("--split", default="train")
    parser.add_argument("--val-fraction", type=float, default=0.0)
    parser.add_argument("--skip-bad-episodes", action="store_true")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    image_size = args.image_size[0] if len(args.image_size) == 1 else tuple(args.image_size[:2])
    path = ingest(args.src, args.out, name=args.name, cameras=[c for c in args.cameras.split(",") if c],
                  image_size=image_size, instruction=args.instruction, split=args.split,
                  val_fraction=args.val_fraction, skip_bad_episodes=args.skip_bad_episodes,
                  overwrite=args.overwrite)
    print(path)
    return path


if __name__ == "__main__":
    main()
