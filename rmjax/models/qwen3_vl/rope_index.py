"""Multimodal RoPE position ids in NumPy, equal to HF Qwen3-VL's ``get_rope_index``.

Text tokens advance one position per token (all three rows equal). A run of image tokens
takes the (t, h, w) coordinates of its merged grid, offset by the current position; the next
text token starts at max + 1. Padding (attention_mask 0) is skipped and gets position 0.
Images are consumed in order across the batch (row-major), as in HF.
"""

from __future__ import annotations

import itertools

import numpy as np


def get_rope_index(input_ids, image_grid_thw, attention_mask, config) -> tuple[np.ndarray, np.ndarray]:
    """MRoPE positions for text+image sequences.

    Args:
      input_ids: ``[B, L]`` int (NumPy or concrete array).
      image_grid_thw: ``[num_images, 3]`` (t, h, w) patch grids, or None for text only.
      attention_mask: ``[B, L]`` (1 = token, 0 = padding), or None.
      config: a ``Qwen3VLConfig``.

    Returns:
      ``(position_ids [3, B, L] int64, rope_deltas [B, 1] int64)``.
    """
    input_ids = np.asarray(input_ids)
    if input_ids.ndim != 2:
        raise ValueError(f"input_ids must be [B, L], got shape {input_ids.shape}")
    if np.any(input_ids == config.video_token_id):
        raise ValueError("input_ids contain video tokens; video inputs are not supported")
    grids = iter(np.zeros((0, 3), np.int64) if image_grid_thw is None else np.asarray(image_grid_thw, np.int64))
    merge = config.vision.spatial_merge_size
    batch, length = input_ids.shape
    valid = np.ones((batch, length), bool) if attention_mask is None else np.asarray(attention_mask).astype(bool)
    position_ids = np.zeros((3, batch, length), np.int64)
    deltas = np.zeros((batch, 1), np.int64)
    for row in range(batch):
        is_image = input_ids[row][valid[row]] == config.image_token_id
        pieces, current = [], 0
        start = 0
        for image_run, group in itertools.groupby(is_image.tolist()):
            size = len(list(group))
            if not image_run:
                pieces.append(np.broadcast_to(np.arange(size) + current, (3, size)))
                current += size
            else:
                grid = next(grids, None)
                if grid is None:
                    raise ValueError(f"sample {row}: a run of {size} image tokens at valid position {start} "
                                     "has no image left in image_grid_thw")
                t, h, w = int(grid[0]), int(grid[1]) // merge, int(grid[2]) // merge
                if t * h * w != size:
                    raise ValueError(f"sample {row}: image-token run of {size} at valid position {start} does not "
                                     f"match image grid {tuple(int(g) for g in grid)} ({t * h * w} merged tokens)")
                tt, hh, ww = np.meshgrid(np.arange(t), np.arange(h), np.arange(w), indexing="ij")
                pieces.append(np.stack([tt, hh, ww]).reshape(3, -1) + current)
                current = int(pieces[-1].max()) + 1
            start += size
        positions = np.concatenate(pieces, axis=1) if pieces else np.zeros((3, 0), np.int64)
        position_ids[:, row, valid[row]] = positions
        deltas[row, 0] = (positions.max() + 1 if positions.size else 0) - positions.shape[1]
    if next(grids, None) is not None:
        raise ValueError("image_grid_thw has more images than runs of image tokens in input_ids")
    return position_ids, deltas
