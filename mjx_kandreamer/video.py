"""Report videos: GIF writing and the open-loop prediction grid (true / model / error rows)."""

from __future__ import annotations

import numpy as np


def openloop_grid(true: np.ndarray, model: np.ndarray) -> np.ndarray:
  """[B, T, H, W, 3] uint8 pairs -> frames [T, 3H, BW, 3]: the true sequence on top, the model's
  frames below it, and their difference (model - true + 1) / 2 at the bottom, as DreamerV3's
  report draws it (grey where the prediction is exact)."""
  if true.shape != model.shape or true.ndim != 5:
    raise ValueError(f'openloop_grid: true {true.shape} and model {model.shape} must both be '
                     '[B, T, H, W, 3]')
  t = true.astype(np.float32) / 255.0
  m = model.astype(np.float32) / 255.0
  error = (m - t + 1.0) / 2.0
  rows = np.concatenate([t, m, error], axis=2)                 # [B, T, 3H, W, 3]
  grid = np.concatenate(list(rows), axis=2)                     # [T, 3H, B*W, 3]
  return np.round(np.clip(grid, 0.0, 1.0) * 255).astype(np.uint8)


def write_gif(path: str, frames: np.ndarray, fps: float = 20.0) -> None:
  """frames [T, H, W, 3] uint8 -> an endlessly looping GIF (Pillow, which brax already needs)."""
  from PIL import Image
  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
    raise ValueError(f'write_gif({path!r}): frames must be non-empty uint8 [T, H, W, 3], got '
                     f'{frames.dtype} {frames.shape}')
  images = [Image.fromarray(f) for f in frames]
  images[0].save(path, save_all=True, append_images=images[1:], loop=0,
                 duration=max(1, int(round(1000 / fps))))
