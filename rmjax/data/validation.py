"""Checks on trajectories before they are written or read, with errors that name what is wrong.

Every check raises :class:`EpisodeError`, whose message names the episode id and the field
(``"episode 'pick_0003', field 'steps/observation/state': 2 non-finite values (first at
step 17)"``). The writer, the ingest tools and the input pipelines all use these checks, so a
bad recording fails the same way wherever it enters.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rmjax.data import schema


class EpisodeError(ValueError):
    """A problem with one episode: ``episode_id`` and ``field`` say where."""

    def __init__(self, episode_id: str, field: str, problem: str):
        self.episode_id = episode_id
        self.field = field
        self.problem = problem
        super().__init__(f"episode {episode_id!r}, field {field!r}: {problem}")


def image_hw(image_size: int | Sequence[int]) -> tuple[int, int]:
    """``128`` or ``(96, 128)`` -> ``(height, width)``."""
    if isinstance(image_size, (int, np.integer)):
        return int(image_size), int(image_size)
    height, width = (int(v) for v in image_size)
    return height, width


def check_finite(episode_id: str, field: str, values: np.ndarray) -> None:
    """Raises if ``values [T, ...]`` holds NaN or inf, naming the first bad step."""
    bad = ~np.isfinite(values)
    if bad.any():
        first_step = int(np.argwhere(bad)[0][0])
        raise EpisodeError(
            episode_id, field, f"{int(bad.sum())} non-finite values (NaN/inf), first at step {first_step}"
        )


def check_labels(
    episode_id: str,
    phase: np.ndarray,
    failure: np.ndarray,
    completion: np.ndarray,
    label_mask: np.ndarray,
) -> None:
    """Raises if a label lies outside its vocabulary at a labelled step (all arrays ``[T]``)."""
    labelled = np.asarray(label_mask, bool)
    ranges = {"phase": schema.NUM_PHASES, "failure": 2, "completion": 2}
    for field, values in (("phase", phase), ("failure", failure), ("completion", completion)):
        values = np.asarray(values)
        bad = labelled & ((values < 0) | (values >= ranges[field]))
        if bad.any():
            step = int(np.argmax(bad))
            raise EpisodeError(
                episode_id,
                f"steps/{field}",
                f"label {int(values[step])} at step {step} is outside [0, {ranges[field]})"
                + (f" (vocabulary {schema.PHASES})" if field == "phase" else ""),
            )


def _as_array(episode_id: str, field: str, value, *, shape: tuple, kind: str, dtype) -> np.ndarray:
    """Checks the shape (None = any) and dtype kind ('f' float, 'i' integer, 'b' bool)."""
    if value is None:
        raise EpisodeError(episode_id, field, "is missing")
    array = np.asarray(value)
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        raise EpisodeError(episode_id, field, f"has shape {array.shape}, expected {shape}")
    kinds = {"f": "fiu", "i": "iu", "b": "biu", "u8": "u"}[kind]
    if array.dtype.kind not in kinds or (kind == "u8" and array.dtype != np.uint8):
        raise EpisodeError(episode_id, field, f"has dtype {array.dtype}, expected {np.dtype(dtype).name}")
    if kind == "b" and array.dtype.kind != "b" and not np.isin(array, (0, 1)).all():
        raise EpisodeError(episode_id, field, "must hold booleans (0/1)")
    return array.astype(dtype, copy=False)


def validate_episode(
    episode: schema.Episode,
    *,
    cameras: Sequence[str],
    image_size: int | Sequence[int],
    state_dim: int,
    action_dim: int,
    labelled: bool,
    min_steps: int = 1,
) -> schema.Episode:
    """Checks one in-memory episode against a dataset's layout; returns it with canonical dtypes.

    Checks: a non-empty id and instruction, exactly the configured cameras, every image
    ``uint8 [T, H, W, 3]`` at ``image_size``, ``state [T, S]`` / ``action [T, A]`` / ``reward
    [T]`` finite floats, labels (when ``labelled``) inside their vocabularies with a ``[T]``
    boolean mask, a known failure type, ``action_repeat >= 1``, at least ``min_steps`` steps
    and non-decreasing timestamps.

    Raises:
      EpisodeError: naming the episode id and the field.
    """
    episode_id = episode.episode_id
    if not isinstance(episode_id, str) or not episode_id.strip():
        raise EpisodeError(str(episode_id), "episode_metadata/episode_id", "must be a non-empty string")
    if not isinstance(episode.instruction, str) or not episode.instruction.strip():
        raise EpisodeError(episode_id, f"steps/{schema.INSTRUCTION_KEY}", "is empty")
    if not isinstance(episode.task, str) or not episode.task.strip():
        raise EpisodeError(episode_id, "episode_metadata/task", "is empty")
    if episode.failure_type not in schema.FAILURE_TYPES:
        raise EpisodeError(
            episode_id, "episode_metadata/failure_type",
            f"{episode.failure_type!r} is not one of {schema.FAILURE_TYPES}",
        )
    if int(episode.action_repeat) < 1:
        raise EpisodeError(episode_id, "episode_metadata/action_repeat", f"{episode.action_repeat} < 1")

    action = _as_array(episode_id, f"steps/{schema.ACTION_KEY}", episode.action,
                       shape=(None, action_dim), kind="f", dtype=np.float32)
    num_steps = action.shape[0]
    if num_steps < min_steps:
        raise EpisodeError(episode_id, "steps", f"has {num_steps} steps, fewer than the {min_steps} required")
    state = _as_array(episode_id, f"steps/observation/{schema.STATE_KEY}", episode.state,
                      shape=(num_steps, state_dim), kind="f", dtype=np.float32)
    reward = _as_array(episode_id, "steps/reward", episode.reward, shape=(num_steps,), kind="f", dtype=np.float32)
    check_finite(episode_id, f"steps/observation/{schema.STATE_KEY}", state)
    check_finite(episode_id, f"steps/{schema.ACTION_KEY}", action)
    check_finite(episode_id, "steps/reward", reward)

    height, width = image_hw(image_size)
    missing = [c for c in cameras if c not in episode.images]
    extra = [c for c in episode.images if c not in cameras]
    if missing or extra:
        raise EpisodeError(
            episode_id, "steps/observation",
            f"cameras {sorted(episode.images)} do not match the dataset's {list(cameras)}"
            + (f" (missing {missing})" if missing else "") + (f" (unexpected {extra})" if extra else ""),
        )
    images = {
        camera: _as_array(episode_id, f"steps/observation/{schema.image_key(camera)}", episode.images[camera],
                          shape=(num_steps, height, width, 3), kind="u8", dtype=np.uint8)
        for camera in cameras
    }

    timestamps = episode.timestamps
    if timestamps is not None:
        timestamps = _as_array(episode_id, "steps/timestamp", timestamps, shape=(num_steps,), kind="f",
                               dtype=np.float64)
        check_finite(episode_id, "steps/timestamp", timestamps)
        if (np.diff(timestamps) < 0).any():
            raise EpisodeError(episode_id, "steps/timestamp", "is not non-decreasing")

    labels = dict(phase=episode.phase, failure=episode.failure, completion=episode.completion,
                  label_mask=episode.label_mask)
    if labelled:
        phase = _as_array(episode_id, "steps/phase", labels["phase"], shape=(num_steps,), kind="i", dtype=np.int32)
        failure = _as_array(episode_id, "steps/failure", labels["failure"], shape=(num_steps,), kind="i",
                            dtype=np.int32)
        completion = _as_array(episode_id, "steps/completion", labels["completion"], shape=(num_steps,),
                               kind="i", dtype=np.int32)
        label_mask = _as_array(episode_id, f"steps/{schema.LABEL_MASK_KEY}", labels["label_mask"],
                               shape=(num_steps,), kind="b", dtype=bool)
        check_labels(episode_id, phase, failure, completion, label_mask)
        labels = dict(phase=phase, failure=failure, completion=completion, label_mask=label_mask)
    else:
        labels = dict(phase=None, failure=None, completion=None, label_mask=None)

    return schema.Episode(
        episode_id=episode_id, task=episode.task, instruction=episode.instruction, images=images,
        state=state, action=action, reward=reward, seed=int(episode.seed), failure_type=episode.failure_type,
        action_repeat=int(episode.action_repeat), success=bool(episode.success), timestamps=timestamps,
        **labels,
    )
