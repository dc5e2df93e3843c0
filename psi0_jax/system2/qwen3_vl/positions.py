"""Positions for Qwen3-VL, computed once per image size on the host (numpy).

Three kinds, all determined by the patch grid and the token layout alone, never by values:
- the ViT's 2-D rotary coordinates (row, column) per patch, in the processor's patch order;
- the bilinear taps that resample the learned square position table to the patch grid;
- the decoder's 3-D (time, height, width) rotary ids, as the reference `get_rope_index` gives
  them for text and image tokens.
Because they depend only on shapes, the jitted forward takes them as inputs (or bakes them in
as constants for a fixed image size) and nothing recompiles for new pixels or words.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float, Int


def merge_order_coords(grid_h: int, grid_w: int, merge: int) -> Int[np.ndarray, "n 2"]:
    """(row, column) of every patch in the processor's order: merge blocks in raster order,
    and within each block its m x m patches in raster order (the merger then reads each run of
    m*m consecutive patches as one token)."""
    if grid_h % merge or grid_w % merge:
        raise ValueError(f"patch grid {grid_h}x{grid_w} is not a multiple of merge size {merge}")
    rows, cols = np.meshgrid(np.arange(grid_h), np.arange(grid_w), indexing="ij")
    shape = (grid_h // merge, merge, grid_w // merge, merge)
    rows = rows.reshape(shape).transpose(0, 2, 1, 3).reshape(-1)
    cols = cols.reshape(shape).transpose(0, 2, 1, 3).reshape(-1)
    return np.stack([rows, cols], axis=-1)


def vision_rotary_coords(grid_thw: tuple[int, int, int], merge: int) -> Int[np.ndarray, "n 2"]:
    """Rotary (row, column) per patch; frames repeat the same coordinates."""
    t, h, w = grid_thw
    return np.tile(merge_order_coords(h, w, merge), (t, 1))


def bilinear_taps(
    grid_thw: tuple[int, int, int], num_grid_per_side: int, merge: int
) -> tuple[Int[np.ndarray, "n 4"], Float[np.ndarray, "n 4"]]:
    """Indices into the flattened (side x side) position table and their weights, resampling it
    with corner-aligned bilinear interpolation onto the h x w grid (so the table's corners land
    on the image's corner patches whatever its size)."""
    t, h, w = grid_thw
    side = num_grid_per_side
    coords = vision_rotary_coords(grid_thw, merge)

    def axis(index: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
        src = index.astype(np.float32) * np.float32(side - 1) / np.float32(max(size - 1, 1))
        floor = np.floor(src)
        taps = floor.astype(np.int64)[:, None] + np.arange(2)
        weights = np.clip(1.0 - np.abs(src[:, None] - taps), 0.0, None).astype(np.float32)
        return np.clip(taps, 0, side - 1), weights

    h_taps, h_weights = axis(coords[:, 0], h)
    w_taps, w_weights = axis(coords[:, 1], w)
    indices = (h_taps[:, :, None] * side + w_taps[:, None, :]).reshape(-1, 4)
    weights = (h_weights[:, :, None] * w_weights[:, None, :]).reshape(-1, 4)
    return indices, weights


def mrope_position_ids(
    input_ids: Int[np.ndarray, "b l"],
    image_token_id: int,
    image_grid_thw: Int[np.ndarray, "k 3"] | None,
    merge: int,
    attention_mask: Bool[np.ndarray, "b l"] | None = None,
) -> tuple[Int[np.ndarray, "3 b l"], Int[np.ndarray, " b"]]:
    """3-D rotary ids (time, height, width) and the per-row delta (max id + 1 - length) that
    continues the positions during generation.

    Text tokens count up on all three axes together. A run of image tokens starting at position
    p takes t = p, h = p + row, w = p + column over its merged grid, and the text after it
    resumes at p + max(rows, columns): an image advances the position by its longer side, not by
    its token count. Padding (attention_mask False) is skipped and gets id 0. Images are
    consumed in order across the batch, one grid per run of image tokens.
    """
    batch, length = input_ids.shape
    mask = np.ones_like(input_ids, bool) if attention_mask is None else attention_mask.astype(bool)
    grids = iter([] if image_grid_thw is None else [tuple(int(x) for x in g) for g in image_grid_thw])
    positions = np.zeros((3, batch, length), np.int64)
    deltas = np.zeros(batch, np.int64)
    for row in range(batch):
        ids = input_ids[row][mask[row]]
        is_image = ids == image_token_id
        pieces, current, start = [], 0, 0
        while start < len(ids):
            end = start
            while end < len(ids) and is_image[end] == is_image[start]:
                end += 1
            if not is_image[start]:
                pieces.append(np.broadcast_to(np.arange(end - start) + current, (3, end - start)))
                current += end - start
            else:
                try:
                    t, h, w = next(grids)
                except StopIteration:
                    raise ValueError("more runs of image tokens than image grids") from None
                lh, lw = h // merge, w // merge
                if (end - start) != t * lh * lw:
                    raise ValueError(
                        f"a run of {end - start} image tokens does not match grid {(t, h, w)} "
                        f"({t * lh * lw} tokens after {merge}x{merge} merging)"
                    )
                tt, hh, ww = np.meshgrid(np.arange(t), np.arange(lh), np.arange(lw), indexing="ij")
                pieces.append(np.stack([tt, hh, ww]).reshape(3, -1) + current)
                current += max(h, w) // merge
            start = end
        row_positions = np.concatenate(pieces, axis=1) if pieces else np.zeros((3, 0), np.int64)
        positions[:, row, mask[row]] = row_positions
        deltas[row] = (row_positions.max() + 1 - len(ids)) if len(ids) else 0
    return positions, deltas
