"""The stage-2 monitor's token sequence: layout, tokenisation and the host-side model inputs.

One window of H timesteps with C cameras becomes one static-length sequence::

  [pad ... pad] <|im_start|> "user\\n" instruction "\\n"          P tokens, left-padded
  for j in 0..H-1:
    for each camera:  <|vision_start|> <|image_pad|> x N <|vision_end|>
    <|state_reward|>                                                   the readout r_j

N = merged tokens per image ((h/16/2) * (w/16/2) for Qwen3-VL). The readout of timestep j
sits at the static index ``PromptLayout.readout_positions[j]``. Causal attention lets r_j see
the instruction and timesteps 0..j only.

Padding (static shapes, ``attention_mask = 0``):
  * the instruction block is left-padded to ``max_instruction_tokens`` (a longer one is
    truncated at the end, with a warning once per instruction);
  * every token of a padded timestep (window steps before the episode start, whose frames
    are copies of frame 0) is masked out, so no valid token attends to it.
Masked tokens are skipped by the MRoPE rope index (``get_rope_index``), so the valid tokens
of a padded window get exactly the positions of the unpadded shorter sequence, and the
readouts at valid steps equal the shorter window's.

The ``<|state_reward|>`` readout token is a NEW vocabulary entry whose embedding row is a
trainable parameter of the monitor (passed to Qwen3-VL as ``token_embedding_overrides``):
  * with a Hugging Face tokenizer its id is the tokenizer's next free id ``len(tokenizer)``
    (what ``add_special_tokens`` would assign); Qwen3-VL's embedding table has spare rows
    past the tokenizer (151,936 rows vs 151,669 ids), so the id stays inside the table;
  * with the byte-level tokenizer (the tiny random configs choose it explicitly; it reads no
    files), see :class:`ByteTokenizer`.

``PromptEncoder.device_batch(batch)`` turns a host batch of ``rmjax.data.pipeline``
(``instruction`` bytes, ``pad_mask``) into the arrays the jitted model reads::

  input_ids      int32 [B, L]
  attention_mask int32 [B, L]     1 = token, 0 = padding
  position_ids   int32 [B, 3, L]  MRoPE (t, h, w); batch-major so it shards like the batch
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from typing import Any

import numpy as np

from rmjax.models.qwen3_vl.config import Qwen3VLConfig
from rmjax.models.qwen3_vl.rope_index import get_rope_index
from rmjax.models.tokenizer import load_tokenizer

READOUT_TOKEN = "<|state_reward|>"
IM_START = "<|im_start|>"
# Keys of ``rmjax.data.pipeline`` batches that stay on the host (byte strings).
HOST_ONLY_KEYS = ("instruction", "episode_id")


def user_turn(instruction: str) -> str:
    """The instruction in Qwen's chat layout (the user turn stays open: images follow)."""
    return f"{IM_START}user\n{instruction}\n"


class ByteTokenizer:
    """Deterministic byte-level tokenizer for tiny random Qwen3-VL configs (no tokenizer files).

    The two highest ids of the vocabulary that are not Qwen3-VL special ids become
    ``readout_token_id`` (``<|state_reward|>``) and ``im_start_id``; every UTF-8 byte b maps to
    ``b % byte_range`` with ``byte_range`` = the smallest special id, so bytes never collide
    with a special id (for a 256-entry vocabulary with specials at 250-253, bytes 250-255
    share ids with 0-5: fine for random tiny models, not a real tokenizer). ``pad_token_id`` 0.
    """

    def __init__(self, qwen_config: Qwen3VLConfig):
        vocab = qwen_config.text.vocab_size
        qwen_special = {qwen_config.image_token_id, qwen_config.video_token_id,
                        qwen_config.vision_start_token_id, qwen_config.vision_end_token_id}
        free = [i for i in range(vocab - 1, -1, -1) if i not in qwen_special][:2]
        if len(free) < 2:
            raise ValueError(f"ByteTokenizer: vocab_size {vocab} leaves no ids for the readout/im_start tokens")
        self.readout_token_id, self.im_start_id = free
        self.byte_range = min(qwen_special | set(free))
        if self.byte_range < 2:
            raise ValueError(f"ByteTokenizer: special ids {sorted(qwen_special | set(free))} leave no room for "
                             f"bytes in vocab_size {vocab}")
        self.pad_token_id = 0

    def encode(self, text: str) -> list[int]:
        ids = []
        for piece_index, piece in enumerate(text.split(IM_START)):
            if piece_index:
                ids.append(self.im_start_id)
            ids.extend(b % self.byte_range for b in piece.encode("utf-8"))
        return ids


class HFTokenizer:
    """A local Hugging Face tokenizer (``rmjax.models.tokenizer.load_tokenizer``) plus the readout id."""

    def __init__(self, tokenizer, qwen_config: Qwen3VLConfig):
        self.tokenizer = tokenizer
        vocab = tokenizer.get_vocab()
        self.readout_token_id = int(vocab[READOUT_TOKEN]) if READOUT_TOKEN in vocab else len(tokenizer)
        if self.readout_token_id >= qwen_config.text.vocab_size:
            raise ValueError(f"readout token id {self.readout_token_id} (= len(tokenizer)) is outside the model's "
                             f"embedding table of {qwen_config.text.vocab_size} rows")
        pad = tokenizer.pad_token_id
        self.pad_token_id = int(pad) if pad is not None else 0

    def encode(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])


# ``make_tokenizer``'s kinds: the byte-level tokenizer of the tiny random configs, or a real HF one.
TOKENIZER_KINDS = ("byte", "hf")


def make_tokenizer(qwen_config: Qwen3VLConfig, kind: str, tokenizer_dir: str | None = None):
    """The tokenizer of ``kind``: ``"byte"`` (:class:`ByteTokenizer`, no files) or ``"hf"`` (the
    HF tokenizer saved in ``tokenizer_dir``, required). Never one in place of the other."""
    if kind not in TOKENIZER_KINDS:
        raise ValueError(f"unknown tokenizer kind {kind!r}; known: {', '.join(TOKENIZER_KINDS)}")
    if kind == "byte":
        if tokenizer_dir:
            raise ValueError(f"the byte-level tokenizer reads no files, but tokenizer_dir={tokenizer_dir!r} was "
                             "given: use kind 'hf' for a Hugging Face tokenizer")
        return ByteTokenizer(qwen_config)
    if not tokenizer_dir:
        raise ValueError("a Hugging Face tokenizer (kind 'hf') needs tokenizer_dir, the directory of its files")
    return HFTokenizer(load_tokenizer(tokenizer_dir), qwen_config)


@dataclasses.dataclass(frozen=True)
class PromptLayout:
    """Static token layout of one window (see the module docstring).

    Attributes:
      num_steps: H, timesteps (readouts) per window.
      num_cameras: C.
      merged_grid_hw: (h, w) merged-token grid of one camera frame (N = h * w tokens).
      spatial_merge_size: the vision tower's merge size (patch grid = merged grid * merge).
      max_instruction_tokens: P, length of the (left-padded) instruction block.
      image_token_id, vision_start_token_id, vision_end_token_id: Qwen3-VL's special ids.
      readout_token_id: id of ``<|state_reward|>``.
      pad_token_id: id written at padded instruction positions (never attended).
    """

    num_steps: int
    num_cameras: int
    merged_grid_hw: tuple[int, int]
    spatial_merge_size: int
    max_instruction_tokens: int
    image_token_id: int
    vision_start_token_id: int
    vision_end_token_id: int
    readout_token_id: int
    pad_token_id: int = 0

    def __post_init__(self):
        for name in ("num_steps", "num_cameras", "spatial_merge_size", "max_instruction_tokens"):
            if getattr(self, name) < 1:
                raise ValueError(f"PromptLayout.{name} must be >= 1, got {getattr(self, name)}")
        if len(self.merged_grid_hw) != 2 or min(self.merged_grid_hw) < 1:
            raise ValueError(f"PromptLayout.merged_grid_hw must be (h, w) >= 1, got {self.merged_grid_hw}")
        object.__setattr__(self, "merged_grid_hw", tuple(int(n) for n in self.merged_grid_hw))

    @property
    def tokens_per_image(self) -> int:
        """N, merged image tokens per camera frame."""
        return self.merged_grid_hw[0] * self.merged_grid_hw[1]

    def image_grid_thw(self, num_images: int) -> np.ndarray:
        """``[num_images, 3]`` (1, h, w) patch grids, as ``get_rope_index`` expects."""
        merge = self.spatial_merge_size
        grid = (1, self.merged_grid_hw[0] * merge, self.merged_grid_hw[1] * merge)
        return np.tile(np.array([grid], np.int64), (num_images, 1))

    @property
    def step_length(self) -> int:
        """Tokens per timestep: C images with their vision_start/end, then the readout."""
        return self.num_cameras * (self.tokens_per_image + 2) + 1

    @property
    def length(self) -> int:
        """L, the whole sequence."""
        return self.max_instruction_tokens + self.num_steps * self.step_length

    @property
    def readout_positions(self) -> tuple[int, ...]:
        """Index of r_j in the sequence for j = 0..H-1."""
        return tuple(self.max_instruction_tokens + (j + 1) * self.step_length - 1 for j in range(self.num_steps))

    def step_ids(self) -> np.ndarray:
        """``[step_length]`` ids of one timestep block."""
        image = [self.vision_start_token_id] + [self.image_token_id] * self.tokens_per_image + \
            [self.vision_end_token_id]
        return np.asarray(image * self.num_cameras + [self.readout_token_id], np.int32)

    def template_ids(self) -> np.ndarray:
        """``[L]`` ids of a window with an empty (all-padding) instruction block."""
        return np.concatenate([np.full((self.max_instruction_tokens,), self.pad_token_id, np.int32),
                               np.tile(self.step_ids(), self.num_steps)])


def layout_for(qwen_config: Qwen3VLConfig, tokenizer, *, num_steps: int, num_cameras: int,
               image_size: tuple[int, int], max_instruction_tokens: int) -> PromptLayout:
    """The layout of ``num_steps`` x ``num_cameras`` frames of ``image_size`` (h, w) pixels."""
    vision = qwen_config.vision
    factor = vision.patch_size * vision.spatial_merge_size
    height, width = image_size
    if height % factor or width % factor:
        raise ValueError(f"image_size {image_size} must be a multiple of patch_size * spatial_merge_size = {factor}")
    return PromptLayout(
        num_steps=num_steps, num_cameras=num_cameras,
        merged_grid_hw=(height // factor, width // factor),
        spatial_merge_size=vision.spatial_merge_size,
        max_instruction_tokens=max_instruction_tokens,
        image_token_id=qwen_config.image_token_id,
        vision_start_token_id=qwen_config.vision_start_token_id,
        vision_end_token_id=qwen_config.vision_end_token_id,
        readout_token_id=tokenizer.readout_token_id, pad_token_id=tokenizer.pad_token_id,
    )


class PromptEncoder:
    """Host-side: instructions + padding masks -> ``input_ids``, ``attention_mask``, ``position_ids``.

    Tokenised instructions and rope positions are cached (per instruction, per padding
    pattern), so encoding a batch is a few NumPy copies after the first batches.
    """

    def __init__(self, layout: PromptLayout, tokenizer, qwen_config: Qwen3VLConfig):
        self.layout = layout
        self.tokenizer = tokenizer
        self.qwen_config = qwen_config
        self._instructions: dict[str, tuple[np.ndarray, int]] = {}
        self._positions: dict[tuple[int, tuple[bool, ...]], np.ndarray] = {}
        self._steps = layout.template_ids()[layout.max_instruction_tokens:]

    def instruction_ids(self, instruction: str | bytes) -> tuple[np.ndarray, int]:
        """``(ids [P] int32 left-padded, number of real tokens)`` of one instruction."""
        if isinstance(instruction, bytes):
            instruction = instruction.decode("utf-8")
        cached = self._instructions.get(instruction)
        if cached is not None:
            return cached
        budget = self.layout.max_instruction_tokens
        ids = self.tokenizer.encode(user_turn(instruction))
        if len(ids) > budget:
            logging.warning("instruction %r has %d tokens > max_instruction_tokens=%d: truncated at the end",
                            instruction[:80], len(ids), budget)
            ids = ids[:budget]
        padded = np.full((budget,), self.layout.pad_token_id, np.int32)
        padded[budget - len(ids):] = ids
        if len(self._instructions) >= 4096:  # bounded: a service sees unboundedly many instructions
            self._instructions.pop(next(iter(self._instructions)))
        self._instructions[instruction] = (padded, len(ids))
        return padded, len(ids)

    def _row_positions(self, input_ids: np.ndarray, attention_mask: np.ndarray, num_instruction: int,
                       pad_mask: np.ndarray) -> np.ndarray:
        key = (num_instruction, tuple(bool(v) for v in pad_mask))
        cached = self._positions.get(key)
        if cached is None:
            grid = self.layout.image_grid_thw(int(pad_mask.sum()) * self.layout.num_cameras)
            positions, _ = get_rope_index(input_ids[None], grid, attention_mask[None], self.qwen_config)
            cached = positions[:, 0].astype(np.int32)
            self._positions[key] = cached
        return cached

    def encode(self, instructions, pad_mask: np.ndarray) -> dict[str, np.ndarray]:
        """Model inputs of a batch.

        Args:
          instructions: ``[B]`` bytes/str.
          pad_mask: ``[B, H]`` bool, False at padded timesteps (before the episode start).
        Returns:
          ``{"input_ids" [B, L] int32, "attention_mask" [B, L] int32, "position_ids" [B, 3, L] int32}``.
        """
        layout = self.layout
        pad_mask = np.asarray(pad_mask, bool)
        batch = len(instructions)
        if pad_mask.shape != (batch, layout.num_steps):
            raise ValueError(f"pad_mask must be [B={batch}, H={layout.num_steps}], got {pad_mask.shape}")
        length, budget = layout.length, layout.max_instruction_tokens
        input_ids = np.empty((batch, length), np.int32)
        attention_mask = np.zeros((batch, length), np.int32)
        position_ids = np.zeros((batch, 3, length), np.int32)
        for row, instruction in enumerate(instructions):
            ids, count = self.instruction_ids(instruction)
            input_ids[row, :budget] = ids
            input_ids[row, budget:] = self._steps
            attention_mask[row, budget - count:budget] = 1
            attention_mask[row, budget:] = np.repeat(pad_mask[row], layout.step_length)
            position_ids[row] = self._row_positions(input_ids[row], attention_mask[row], count, pad_mask[row])
        return {"input_ids": input_ids, "attention_mask": attention_mask, "position_ids": position_ids}

    def device_batch(self, batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """A pipeline batch -> the numeric arrays the jitted step reads.

        Adds the encoded prompt, drops the byte-string keys, and folds ``valid`` (False for
        evaluation padding rows) into ``label_mask`` so padding rows never count.
        """
        for key in ("instruction", "pad_mask", "frames"):
            if key not in batch:
                raise KeyError(f"monitor batch has no {key!r} (keys: {sorted(batch)})")
        out = {key: np.asarray(value) for key, value in batch.items() if key not in HOST_ONLY_KEYS}
        out.update(self.encode(batch["instruction"], batch["pad_mask"]))
        if "valid" in out and "label_mask" in out:
            out["label_mask"] = out["label_mask"] & out["valid"][:, None].astype(bool)
        return out
