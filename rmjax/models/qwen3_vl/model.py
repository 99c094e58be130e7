"""Qwen3-VL (vision tower + text decoder + LM head) in Flax linen, with HF's input layout.

``Qwen3VL(config).apply({'params': params}, input_ids, pixel_values, image_grid_thw,
attention_mask)`` computes what ``transformers.Qwen3VLForConditionalGeneration`` computes.
Images come either as HF's flattened patches (``pixel_values [num_patches, C*T*P*P]`` with a
concrete ``image_grid_thw``) or as raw ``images [B, N, H, W, 3]`` preprocessed in JAX. Images
are grouped by grid size and each group runs through the tower as one ``[n, S, D]`` batch,
so every shape is static and the whole forward jits.

Under ``jax.jit`` ``input_ids`` is traced: pass ``position_ids`` (from
:func:`rmjax.models.qwen3_vl.get_rope_index` in the input pipeline) whenever images are
present. With concrete ids a wrong image-token count raises ``ValueError``; with traced ids
it cannot be checked at trace time, so the outputs are poisoned with NaN instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from rmjax.lora import Dense
from rmjax.models.qwen3_vl.config import Qwen3VLConfig
from rmjax.models.qwen3_vl.preprocess import images_to_patches
from rmjax.models.qwen3_vl.rope_index import get_rope_index
from rmjax.models.qwen3_vl.text import Qwen3TextModel
from rmjax.models.qwen3_vl.vision import Qwen3VisionModel


@flax.struct.dataclass
class Qwen3VLOutput:
    """Outputs of :class:`Qwen3VL`.

    Attributes:
      logits: ``[B, L, V]`` (None when ``compute_logits=False``).
      hidden_states: ``[B, L, D]`` final hidden states (after the last norm).
      image_embeds: merged vision tokens: ``[num_images, tokens, D]`` when all images share
        one grid, else a tuple of ``[tokens_i, D]`` per image (None without images).
      deepstack_features: tuple over deepstack levels, each laid out like ``image_embeds``.
    """

    logits: jax.Array | None
    hidden_states: jax.Array
    image_embeds: Any = None
    deepstack_features: tuple = ()


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _checked_grid(pixel_values, image_grid_thw, vision) -> np.ndarray:
    """Validates ``image_grid_thw`` (concrete ints, t == 1, merge-divisible) against ``pixel_values``."""
    if _is_traced(image_grid_thw):
        raise ValueError("image_grid_thw must be a concrete NumPy int array [num_images, 3] (it fixes static "
                         "shapes); do not pass it through jit as a traced argument")
    grid = np.asarray(image_grid_thw)
    if grid.ndim != 2 or grid.shape[1] != 3 or not np.issubdtype(grid.dtype, np.integer):
        raise ValueError(f"image_grid_thw must be an int array [num_images, 3], got {grid.dtype} {grid.shape}")
    if np.any(grid[:, 0] != 1):
        raise ValueError(f"image_grid_thw temporal sizes must be 1 (still images), got {grid[:, 0].tolist()}")
    merge = vision.spatial_merge_size
    if np.any(grid[:, 1:] % merge):
        raise ValueError(f"image_grid_thw h, w must be multiples of spatial_merge_size {merge}, got {grid.tolist()}")
    num_patches = int(grid.prod(-1).sum())
    if pixel_values.ndim != 2 or tuple(pixel_values.shape) != (num_patches, vision.patch_dim):
        raise ValueError(f"pixel_values must be [{num_patches}, {vision.patch_dim}] for image_grid_thw "
                         f"{grid.tolist()}, got {tuple(pixel_values.shape)}")
    return grid


class Qwen3VL(nn.Module):
    """Qwen3-VL for conditional generation. Params: ``visual``, ``language_model``, [``lm_head``]."""

    config: Qwen3VLConfig

    def setup(self):
        cfg = self.config
        runtime = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, remat=cfg.remat, lora=cfg.lora,
                       attention_impl=cfg.attention_impl)
        self.visual = Qwen3VisionModel(cfg.vision, **runtime)
        self.language_model = Qwen3TextModel(cfg.text, **runtime)
        if not cfg.tie_word_embeddings:
            self.lm_head = Dense(cfg.text.vocab_size, ("embed", "vocab"), use_bias=False, lora=cfg.lora,
                                 dtype=jnp.dtype(cfg.dtype), param_dtype=jnp.dtype(cfg.param_dtype))

    def encode_images(self, pixel_values, image_grid_thw):
        """HF flattened patches -> per-grid-group vision outputs.

        Args:
          pixel_values: ``[num_patches, C*T*P*P]`` (HF processor output, images concatenated).
          image_grid_thw: concrete ``[num_images, 3]``.

        Returns:
          ``(flat_embeds [T_img, D], flat_deepstack tuple of [T_img, D], image_embeds,
          deepstack_features)`` with the last two laid out as in :class:`Qwen3VLOutput`.
        """
        grid = _checked_grid(pixel_values, image_grid_thw, self.config.vision)
        groups: dict[tuple[int, int], list[int]] = {}
        for index, (_, h, w) in enumerate(grid.tolist()):
            groups.setdefault((h, w), []).append(index)
        if len(groups) == 1:  # fixed-size images: one [num_images, S, C*T*P*P] batch
            ((h, w),) = groups
            merged, deepstack = self.visual(pixel_values.reshape(len(grid), h * w, -1), (h, w))
            flat_deepstack = tuple(d.reshape(-1, d.shape[-1]) for d in deepstack)
            return merged.reshape(-1, merged.shape[-1]), flat_deepstack, merged, deepstack
        offsets = np.concatenate([[0], np.cumsum(grid.prod(-1))])
        per_image: list[Any] = [None] * len(grid)
        for (h, w), members in groups.items():
            patches = jnp.stack([pixel_values[offsets[i]:offsets[i + 1]] for i in members])
            merged, deepstack = self.visual(patches, (h, w))
            for j, i in enumerate(members):
                per_image[i] = (merged[j], tuple(d[j] for d in deepstack))
        flat = jnp.concatenate([m for m, _ in per_image])
        levels = len(per_image[0][1])
        flat_deepstack = tuple(jnp.concatenate([d[k] for _, d in per_image]) for k in range(levels))
        image_embeds = tuple(m for m, _ in per_image)
        deepstack_features = tuple(tuple(d[k] for _, d in per_image) for k in range(levels))
        return flat, flat_deepstack, image_embeds, deepstack_features

    def __call__(
        self,
        input_ids,
        pixel_values=None,
        image_grid_thw=None,
        attention_mask=None,
        *,
        images=None,
        position_ids=None,
        token_embedding_overrides: Mapping[int, jax.Array] | None = None,
        compute_logits: bool = True,
    ) -> Qwen3VLOutput:
        """Forward pass.

        Args:
          input_ids: ``[B, L]`` int; image positions hold ``config.image_token_id``.
          pixel_values: ``[num_patches, C*T*P*P]`` HF-layout patches, with ``image_grid_thw``.
          image_grid_thw: concrete ``[num_images, 3]`` int.
          attention_mask: ``[B, L]`` 1 = token, 0 = padding.
          images: alternatively ``[B, N, H, W, 3]`` values in [0, 255] (N images per sample,
            in sequence order); H, W multiples of 32.
          position_ids: ``[3, B, L]`` MRoPE positions (or ``[B, L]``, broadcast); default: HF's
            rope index for concrete ids, ``arange(L)`` for text only.
          token_embedding_overrides: ``{token_id: [D]}`` embedding rows replacing the table's
            (e.g. the stage-2 monitor's learned readout-token embedding).
          compute_logits: False skips the LM head (``logits=None``).
        """
        cfg = self.config
        if input_ids.ndim != 2:
            raise ValueError(f"input_ids must be [B, L], got shape {tuple(input_ids.shape)}")
        batch, length = input_ids.shape
        if images is not None:
            if pixel_values is not None:
                raise ValueError("pass either images or pixel_values, not both")
            if images.ndim != 5 or images.shape[0] != batch:
                raise ValueError(f"images must be [B={batch}, N, H, W, 3], got shape {tuple(images.shape)}")
            patches, (h, w) = images_to_patches(images, cfg.vision)
            num_images = batch * images.shape[1]
            pixel_values = patches.reshape(num_images * h * w, cfg.vision.patch_dim)
            image_grid_thw = np.tile(np.array([[1, h, w]], np.int64), (num_images, 1))
        elif (pixel_values is None) != (image_grid_thw is None):
            raise ValueError("pixel_values and image_grid_thw must be given together")

        visual_mask = input_ids == cfg.image_token_id
        concrete_ids = None if _is_traced(input_ids) else np.asarray(input_ids)
        found = None if concrete_ids is None else int(np.sum(concrete_ids == cfg.image_token_id))
        flat = flat_deepstack = image_embeds = None
        deepstack_features: tuple = ()
        count_ok = None
        if pixel_values is not None:
            grid = _checked_grid(pixel_values, image_grid_thw, cfg.vision)
            expected = int(grid.prod(-1).sum()) // cfg.vision.spatial_merge_size**2
            if found is None:
                count_ok = jnp.sum(visual_mask) == expected
            elif found != expected:
                raise ValueError(f"input_ids hold {found} image tokens (id {cfg.image_token_id}) but the "
                                 f"images give {expected} merged tokens (image_grid_thw {grid.tolist()})")
            flat, flat_deepstack, image_embeds, deepstack_features = self.encode_images(pixel_values, grid)
        elif found:
            raise ValueError(f"input_ids hold {found} image tokens (id {cfg.image_token_id}) but no images were "
                             "given")

        if position_ids is None:
            if pixel_values is not None:
                if concrete_ids is None or _is_traced(attention_mask):
                    raise ValueError("with images under jit, pass position_ids (rmjax.models.qwen3_vl."
                                     "get_rope_index on the host)")
                position_ids, _ = get_rope_index(concrete_ids, np.asarray(image_grid_thw),
                                                 None if attention_mask is None else np.asarray(attention_mask),
                                                 cfg)
            else:
                position_ids = np.broadcast_to(np.arange(length), (3, batch, length))
        position_ids = jnp.asarray(position_ids)
        if position_ids.ndim == 2:
            position_ids = jnp.broadcast_to(position_ids[None], (3, batch, length))
        if position_ids.shape != (3, batch, length):
            raise ValueError(f"position_ids must be [3, {batch}, {length}], got {tuple(position_ids.shape)}")

        hidden = self.language_model(
            input_ids, position_ids, attention_mask,
            visual_mask=visual_mask, visual_embeds=flat, deepstack_embeds=flat_deepstack or (),
            token_embedding_overrides=token_embedding_overrides,
        )
        logits = None
        if compute_logits:
            logits = self.language_model.attend(hidden) if cfg.tie_word_embeddings else self.lm_head(hidden)
            logits = nn.with_logical_constraint(logits, ("act_batch", "act_length", "act_vocab"))
        if count_ok is not None:  # traced ids: a wrong image-token count poisons the outputs
            hidden = jnp.where(count_ok, hidden, jnp.nan)
            logits = None if logits is None else jnp.where(count_ok, logits, jnp.nan)
        return Qwen3VLOutput(logits=logits, hidden_states=hidden, image_embeds=image_embeds,
                             deepstack_features=deepstack_features)


def dummy_inputs(config: Qwen3VLConfig) -> dict[str, Any]:
    """The smallest inputs that touch every parameter: one sample with one 32x32 image."""
    vision = config.vision
    merge = vision.spatial_merge_size
    input_ids = np.full((1, 3), config.image_token_id, np.int32)
    input_ids[0, 0], input_ids[0, 2] = config.vision_start_token_id, config.vision_end_token_id
    return dict(
        input_ids=input_ids,
        pixel_values=np.zeros((merge * merge, vision.patch_dim), np.float32),
        image_grid_thw=np.array([[1, merge, merge]], np.int64),
    )


def init_variables(config: Qwen3VLConfig, rng: jax.Array) -> dict[str, Any]:
    """Random ``{'params': ...}`` for the whole model, leaves boxed as ``nn.Partitioned``.

    Wrap in ``jax.eval_shape`` for shapes and logical axes only (e.g. the 4B model).
    """
    return Qwen3VL(config).init(rng, **dummy_inputs(config))
