"""Qwen3-VL image preprocessing in JAX, equal to HF's image processor for sides that are
multiples of ``patch_size * spatial_merge_size`` (32) and need no resize.

HF's processor: rescale by 1/255, normalise with the processor mean/std (0.5 for Qwen3-VL),
repeat a still image ``temporal_patch_size`` times, cut ``patch_size`` patches, flatten each
as ``(C, T, ph, pw)`` and order patches in merge blocks: all ``merge x merge`` patches of one
merged token are contiguous, merged tokens row-major over ``(h / merge, w / merge)``.
"""

from __future__ import annotations

import jax.numpy as jnp

# Qwen3-VL's processor normalisation (preprocessor_config.json of the released checkpoints).
QWEN3_VL_IMAGE_MEAN = (0.5, 0.5, 0.5)
QWEN3_VL_IMAGE_STD = (0.5, 0.5, 0.5)


def to_merge_block_order(grid, merge: int, *, feature_ndim: int = 1):
    """Raster patch grid -> merge-block order.

    Args:
      grid: ``[..., h, w, *feature]`` with ``feature_ndim`` trailing feature axes.
      merge: spatial merge size (2).

    Returns:
      ``[..., h*w, *feature]``; index ``((bi * (w/m) + bj) * m + i) * m + j`` holds raster
      patch ``(bi*m + i, bj*m + j)``.
    """
    axis_h = grid.ndim - 2 - feature_ndim
    lead, (h, w), feature = grid.shape[:axis_h], grid.shape[axis_h:axis_h + 2], grid.shape[axis_h + 2:]
    if h % merge or w % merge:
        raise ValueError(f"patch grid {(h, w)} is not divisible by the merge size {merge}")
    blocks = grid.reshape(*lead, h // merge, merge, w // merge, merge, *feature)
    n = len(lead)
    order = (*range(n), n, n + 2, n + 1, n + 3, *range(n + 4, blocks.ndim))
    return blocks.transpose(order).reshape(*lead, h * w, *feature)


def from_merge_block_order(tokens, merge: int, grid_hw: tuple[int, int], *, feature_ndim: int = 1):
    """Inverse of :func:`to_merge_block_order`: ``[..., h*w, *feature]`` -> ``[..., h, w, *feature]``."""
    h, w = grid_hw
    axis_s = tokens.ndim - 1 - feature_ndim
    lead, feature = tokens.shape[:axis_s], tokens.shape[axis_s + 1:]
    if tokens.shape[axis_s] != h * w:
        raise ValueError(f"{tokens.shape[axis_s]} tokens do not fill a {h}x{w} grid")
    blocks = tokens.reshape(*lead, h // merge, w // merge, merge, merge, *feature)
    n = len(lead)
    order = (*range(n), n, n + 2, n + 1, n + 3, *range(n + 4, blocks.ndim))
    return blocks.transpose(order).reshape(*lead, h, w, *feature)


def images_to_patches(images, vision_config, *, image_mean=QWEN3_VL_IMAGE_MEAN, image_std=QWEN3_VL_IMAGE_STD):
    """Images -> HF-layout flattened patches in merge-block order.

    Args:
      images: ``[..., H, W, C]`` uint8 or float values in [0, 255]; H, W multiples of
        ``patch_size * spatial_merge_size``.
      vision_config: a ``Qwen3VLVisionConfig``.
      image_mean, image_std: per-channel normalisation after rescaling to [0, 1].

    Returns:
      ``(patches [..., S, C*T*P*P] float32, (h, w))`` with ``S = h * w`` patches per image.
    """
    patch, merge, temporal = vision_config.patch_size, vision_config.spatial_merge_size, \
        vision_config.temporal_patch_size
    channels = vision_config.in_channels
    if images.ndim < 3 or images.shape[-1] != channels:
        raise ValueError(f"images must be [..., H, W, {channels}], got shape {tuple(images.shape)}")
    height, width = images.shape[-3:-1]
    factor = patch * merge
    if height % factor or width % factor:
        raise ValueError(f"image size {height}x{width} must be a multiple of {factor} on both sides "
                         "(resize first: HF's processor would resize it)")
    h, w = height // patch, width // patch
    pixels = jnp.asarray(images).astype(jnp.float32) * jnp.float32(1.0 / 255.0)
    pixels = (pixels - jnp.asarray(image_mean, jnp.float32)) / jnp.asarray(image_std, jnp.float32)
    lead = pixels.shape[:-3]
    grid = pixels.reshape(*lead, h, patch, w, patch, channels)
    n = len(lead)
    grid = grid.transpose(*range(n), n, n + 2, n + 4, n + 1, n + 3)  # [..., h, w, C, ph, pw]
    grid = jnp.broadcast_to(grid[..., None, :, :], (*grid.shape[:-2], temporal, patch, patch))
    grid = grid.reshape(*lead, h, w, vision_config.patch_dim)
    return to_merge_block_order(grid, merge), (h, w)
