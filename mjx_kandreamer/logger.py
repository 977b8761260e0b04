"""Run logs: metrics.jsonl (one JSON object per line, flushed each write), TensorBoard scalars
(tensorboardX, when installed) and a one-line progress bar on stderr."""

from __future__ import annotations

import json
import math
import os
import sys
import time
import warnings


def drop_after(path: str, frames: int) -> int:
  """Rewrites metrics.jsonl `path` without its lines past `frames` env frames (a resumed run
  restarts from a checkpoint at `frames`); returns how many lines it dropped."""
  if not os.path.isfile(path):
    return 0
  with open(path) as f:
    lines = f.read().splitlines()
  def keep(line):
    try:
      return json.loads(line).get('env_frames', 0) <= frames
    except ValueError:
      return False
  kept = [line for line in lines if line.strip() and keep(line)]
  if len(kept) < len(lines):
    tmp = path + '.tmp'
    with open(tmp, 'w') as f:
      f.write(''.join(line + '\n' for line in kept))
    os.replace(tmp, path)
  return len(lines) - len(kept)


class Logger:

  def __init__(self, logdir: str, total_frames: int, seed: int | None = None):
    os.makedirs(logdir, exist_ok=True)
    self.logdir = logdir
    self.seed = seed
    self.path = os.path.join(logdir, 'metrics.jsonl')
    self.shown = False
    self.last_train = self.last_eval = None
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

  def progress(self, frames: int, train_return, eval_return, fps: float):
    """One progress line (rewritten in place): frames, the last training-episode and eval
    returns (each kept until a newer one comes), FPS, elapsed time and ETA."""
    self.shown = True
    if train_return is not None:
      self.last_train = train_return
    if eval_return is not None:
      self.last_eval = eval_return
    done = min(1.0, frames / self.total)
    elapsed = time.time() - self.start
    eta = (self.total - frames) / fps if fps > 0 else float('inf')
    bar = '#' * int(30 * done) + '-' * (30 - int(30 * done))
    text = lambda v: f'{v:7.1f}' if v is not None else '    n/a'
    eta_text = f'{eta / 60:6.1f} min' if math.isfinite(eta) else '     n/a'
    sys.stderr.write(f'\r[{bar}] {frames:>9,}/{self.total:,} frames  train return '
                     f'{text(self.last_train)}  eval {text(self.last_eval)}  {fps:7.1f} FPS  '
                     f'elapsed {elapsed / 60:5.1f} min  ETA {eta_text}')
    sys.stderr.flush()

  def close(self):
    if self.shown:
      sys.stderr.write('\n')
    if self.tb is not None:
      self.tb.close()
