"""Run logs: metrics.jsonl (one JSON object per line, flushed each write), TensorBoard scalars
(tensorboardX, when installed) and a one-line progress bar on stderr."""

from __future__ import annotations

import json
import math
import os
import sys
import time
import warnings


class Logger:

  def __init__(self, logdir: str, total_frames: int, seed: int | None = None):
    os.makedirs(logdir, exist_ok=True)
    self.logdir = logdir
    self.seed = seed
    self.path = os.path.join(logdir, 'metrics.jsonl')
    self.shown = False
    self.total = total_frames
    self.start = time.time()
    try:
      from tensorboardX import SummaryWriter
      self.tb = SummaryWriter(logdir)
    except ImportError:
      warnings.warn('tensorboardX is not installed: metrics go to metrics.jsonl only')
      self.tb = None

  def write(self, frames: int, metrics: dict):
    clean = {k: (float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v)
             for k, v in metrics.items()}
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
             for k, v in clean.items()}
    with open(self.path, 'a') as f:
      seed = {} if self.seed is None else {'seed': self.seed}
      f.write(json.dumps({'env_frames': frames, **seed, **clean}) + '\n')
    if self.tb is not None:
      for k, v in clean.items():
        if isinstance(v, float):
          self.tb.add_scalar(k, v, frames)
      self.tb.flush()

  def progress(self, frames: int, ret, fps: float):
    self.shown = True
    done = min(1.0, frames / self.total)
    elapsed = time.time() - self.start
    eta = (self.total - frames) / fps if fps > 0 else float('inf')
    bar = '#' * int(30 * done) + '-' * (30 - int(30 * done))
    ret_text = f'{ret:7.1f}' if ret is not None else '    n/a'
    eta_text = f'{eta / 60:6.1f} min' if math.isfinite(eta) else '     n/a'
    sys.stderr.write(f'\r[{bar}] {frames:>9,}/{self.total:,} frames  return {ret_text}  '
                     f'{fps:7.1f} FPS  elapsed {elapsed / 60:5.1f} min  ETA {eta_text}')
    sys.stderr.flush()

  def close(self):
    if self.shown:
      sys.stderr.write('\n')
    if self.tb is not None:
      self.tb.close()
