"""Synthetic episodes for tests and benchmarks: small, deterministic, and with learnable signal.

Each episode is a scripted "pick and place" of a coloured square: phases run
reach -> pick -> transport -> place (indices into ``schema.PHASES``); the square's colour is
the phase's colour and its position moves along a path whose progress follows the phase, so
a model can read phase, failure and completion off the frames. Failed episodes (every third
one) freeze the square and its phase from their failure step on and never complete; completion is 1 from
the step the square reaches the goal. State holds the square's position and velocity (padded
to ``state_dim``); actions are the next displacement (padded to ``action_dim``).

    episodes = make_synthetic_episodes(4, T=24, cameras=("front", "wrist"), image_size=32,
                                       labelled=True, seed=0)
    path = write_synthetic_dataset(tmp_path, episodes, cameras=("front", "wrist"), image_size=32)
"""

from __future__ import annotations

import numpy as np

from data_pipelines.rlds_writer import episode_to_example, features_dict, write_rlds_dataset, write_tfds
from rmjax.data import schema

SYNTHETIC_PHASES = ("reach", "pick", "transport", "place")
PHASE_COLOURS = {  # RGB per phase index
    schema.PHASE_TO_INDEX["reach"]: (230, 40, 40),
    schema.PHASE_TO_INDEX["pick"]: (40, 200, 40),
    schema.PHASE_TO_INDEX["transport"]: (40, 60, 230),
    schema.PHASE_TO_INDEX["place"]: (230, 220, 40),
}
STATE_DIM = 8
ACTION_DIM = 4


def make_synthetic_episodes(
    n: int,
    *,
    T: int | tuple[int, int] = 24,
    cameras=("front", "wrist"),
    image_size: int = 32,
    labelled: bool = True,
    seed: int = 0,
    state_dim: int = STATE_DIM,
    action_dim: int = ACTION_DIM,
    task: str = "synthetic_pick_place",
    id_prefix: str = "synthetic",
) -> list[schema.Episode]:
    """``n`` deterministic episodes; ``T`` is a length or an inclusive ``(min, max)`` range."""
    if state_dim < 4 or action_dim < 2:
        raise ValueError("synthetic episodes need state_dim >= 4 and action_dim >= 2")
    rng = np.random.default_rng(seed)
    episodes = []
    for index in range(n):
        num_steps = int(T) if np.isscalar(T) else int(rng.integers(T[0], T[1] + 1))
        failed = index % 3 == 2
        episodes.append(_one_episode(rng, index, num_steps, failed, cameras, image_size, labelled, state_dim,
                                     action_dim, task, id_prefix, seed))
    return episodes


def _one_episode(rng, index, num_steps, failed, cameras, image_size, labelled, state_dim, action_dim, task,
                 id_prefix, seed):
    # Phase boundaries: four phases of random (positive) length covering 85% of the episode.
    active = max(4, int(num_steps * 0.85))
    cuts = np.sort(rng.choice(np.arange(1, active), size=3, replace=False)) if active > 4 else np.array([1, 2, 3])
    phase_names = np.searchsorted(cuts, np.arange(num_steps), side="right").clip(0, 3)
    phase = np.array([schema.PHASE_TO_INDEX[SYNTHETIC_PHASES[p]] for p in phase_names], np.int32)
    progress = np.clip(np.arange(num_steps) / max(active - 1, 1), 0.0, 1.0)
    failure = np.zeros(num_steps, np.int32)
    if failed:
        fail_step = int(rng.integers(1, max(2, active)))
        failure[fail_step:] = 1
        progress[fail_step:] = progress[fail_step]
        phase[fail_step:] = phase[fail_step]  # the stalled arm stays in its phase
    completion = ((progress >= 1.0) & (failure == 0)).astype(np.int32)
    start, goal = rng.uniform(0.15, 0.35, 2), rng.uniform(0.65, 0.85, 2)
    position = start[None] + progress[:, None] * (goal - start)[None]  # [T, 2] in [0, 1]
    velocity = np.diff(position, axis=0, prepend=position[:1])
    state = np.zeros((num_steps, state_dim), np.float32)
    state[:, :2], state[:, 2:4] = position, velocity
    state[:, 4:] = rng.normal(0, 0.01, (num_steps, state_dim - 4))
    action = np.zeros((num_steps, action_dim), np.float32)
    action[:, :2] = np.diff(position, axis=0, append=position[-1:]) * 10
    action[:, 2:] = rng.normal(0, 0.1, (num_steps, action_dim - 2))
    images = {camera: _render(position, phase, image_size, offset=k) for k, camera in enumerate(cameras)}
    label_mask = np.ones(num_steps, bool)
    return schema.Episode(
        episode_id=f"{id_prefix}_{seed}_{index:04d}",
        task=task,
        instruction="pick up the square and place it on the goal",
        images=images,
        state=state,
        action=action,
        reward=completion.astype(np.float32),
        seed=seed * 1000 + index,
        failure_type="arm_stall" if failed else "none",
        action_repeat=1 + index % 3,
        success=bool(completion[-1]),
        phase=phase if labelled else None,
        failure=failure if labelled else None,
        completion=completion if labelled else None,
        label_mask=label_mask if labelled else None,
        timestamps=np.arange(num_steps, dtype=np.float64) * 0.0125 * (1 + index % 3),
    )


def _render(position, phase, image_size, offset):
    """uint8 [T, size, size, 3]: a grey background (camera-dependent shade), a coloured square."""
    num_steps = position.shape[0]
    frames = np.full((num_steps, image_size, image_size, 3), 60 + 30 * offset, np.uint8)
    side = max(2, image_size // 6)
    for t in range(num_steps):
        row, col = (position[t, ::-1] if offset % 2 else position[t]) * (image_size - side)
        row, col = int(row), int(col)
        frames[t, row:row + side, col:col + side] = PHASE_COLOURS[int(phase[t])]
    return frames


def write_synthetic_dataset(out_dir, episodes=None, *, splits=None, name="synthetic", cameras=("front", "wrist"),
                            image_size=32, labelled=True, **kwargs) -> str:
    """Writes synthetic episodes with the rmjax writer; returns the dataset directory."""
    first = episodes[0] if episodes is not None else next(iter(splits.values()))[0]
    return write_rlds_dataset(
        str(out_dir), episodes, splits=splits, name=name, cameras=cameras, image_size=image_size,
        state_dim=first.state.shape[1], action_dim=first.action.shape[1], labelled=labelled, **kwargs,
    )


def write_unchecked_dataset(out_dir, episodes, *, name="unchecked", cameras=("front", "wrist"), image_size=32,
                            labelled=True) -> str:
    """Writes episodes in the rmjax layout *without* validation: bad data for reader tests.

    No statistics file is written (the pipelines then compute statistics from the scan).
    """
    features = features_dict(cameras=cameras, image_size=image_size, state_dim=episodes[0].state.shape[1],
                             action_dim=episodes[0].action.shape[1], labelled=labelled)
    examples = ((e.episode_id, episode_to_example(e, cameras=cameras, labelled=labelled)) for e in episodes)
    return write_tfds(str(out_dir), name, features, {"train": examples})
