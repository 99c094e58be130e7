"""The rmjax trajectory schema: the one place that names RLDS keys and the phase vocabulary.

An rmjax dataset is an RLDS dataset written with tensorflow-datasets (readable with
``tfds.builder_from_directory(DIR)``). Per episode:

  steps/observation/image_<camera>  uint8 [H, W, 3], encoded (PNG by default)
  steps/observation/state           float32 [S]  robot proprioception
  steps/action                      float32 [A]  commanded action
  steps/language_instruction        string
  steps/is_first, is_last, is_terminal   bool
  steps/reward, steps/discount      float32
  steps/phase                       int32  index into PHASES (0 where unlabelled)
  steps/failure                     int32  {0, 1}
  steps/completion                  int32  {0, 1}
  steps/label_mask                  bool   True where phase/failure/completion are labelled
  episode_metadata/episode_id       string  unique within the dataset
  episode_metadata/task             string
  episode_metadata/seed             int64
  episode_metadata/failure_type     string  one of FAILURE_TYPES
  episode_metadata/action_repeat    int32   control-rate divisor (1 = native rate)
  episode_metadata/success          bool

Dataset statistics (mean/std/min/max of state and action) live beside the data in
``STATISTICS_FILE`` (JSON), the content digests of every episode in ``FINGERPRINT_FILE``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Shared 7-class phase vocabulary. It mirrors the paper's union of per-task phases
# (None, Pick, Handover, Place, Transport, Insert, Push): the single-arm Meta-World tasks have
# no hand-over, whose slot is taken by an explicit "reach" (approach before contact).
PHASES: tuple[str, ...] = ("none", "reach", "pick", "transport", "place", "insert", "push")
NUM_PHASES = len(PHASES)
PHASE_TO_INDEX = {name: index for index, name in enumerate(PHASES)}

FAILURE_TYPES: tuple[str, ...] = (
    "none",            # nominal run
    "drop",            # gripper forced open mid-transport
    "missed_grasp",    # grasp target offset, the gripper closes on nothing
    "arm_stall",       # arm frozen from some step on
    "action_noise",    # heavy Gaussian noise on every action
    "knocked_away",    # object pushed away from the gripper
    "transient",       # a fault the expert recovers from (episode still succeeds)
)

IMAGE_KEY_PREFIX = "image_"
STATE_KEY = "state"
ACTION_KEY = "action"
INSTRUCTION_KEY = "language_instruction"
LABEL_KEYS = ("phase", "failure", "completion")
LABEL_MASK_KEY = "label_mask"
STATISTICS_FILE = "dataset_statistics.json"
FINGERPRINT_FILE = "fingerprint.json"   # content digests (rmjax.data.fingerprint)


def image_key(camera: str) -> str:
    """``'corner'`` -> ``'image_corner'`` (the key under ``steps/observation``)."""
    return IMAGE_KEY_PREFIX + camera


@dataclasses.dataclass
class Episode:
    """One trajectory in memory, before it is written as RLDS (generator and ingest output).

    Labels are all None for an unlabelled episode, or all set (with ``label_mask`` saying
    which steps carry labels).
    """

    episode_id: str
    task: str
    instruction: str
    images: dict[str, np.ndarray]          # camera -> uint8 [T, H, W, 3]
    state: np.ndarray                      # float32 [T, S]
    action: np.ndarray                     # float32 [T, A]
    reward: np.ndarray                     # float32 [T]
    seed: int = 0
    failure_type: str = "none"
    action_repeat: int = 1
    success: bool = False
    phase: np.ndarray | None = None        # int32 [T], indices into PHASES
    failure: np.ndarray | None = None      # int32 [T] in {0, 1}
    completion: np.ndarray | None = None   # int32 [T] in {0, 1}
    label_mask: np.ndarray | None = None   # bool [T]
    timestamps: np.ndarray | None = None   # float64 [T] seconds since the episode start

    @property
    def num_steps(self) -> int:
        return int(self.action.shape[0])

    @property
    def labelled(self) -> bool:
        return self.phase is not None
