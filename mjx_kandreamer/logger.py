"""Run logs: metrics.jsonl (one JSON object per line, flushed each write), TensorBoard scalars
(tensorboardX, when installed) and a progress line on stderr (a bar rewritten in place on a
terminal, one line per metric line in a log file)."""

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
    self.tty = sys.stderr.isatty()
    self.last = {}                  # the newest value of each progress field
    self.total = total_frames
    self.start = time.time()
    self.anchor = None              # (frames, time) of the first progress line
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
      # An evaluation's line (impl.eval_in_loop) is drawn at the frames of its parameters.
      step = int(clean.pop('eval/env_frames', frames))
      for k, v in clean.items():
        if isinstance(v, float):
          self.tb.add_scalar(k, v, step)
      self.tb.flush()

  def progress(self, frames: int, values: dict, fps: float):
    """The progress line: frames, the newest training-episode and eval returns (and success
    rates where `values` has them; each kept until a newer one comes), FPS, elapsed time and
    ETA. On a terminal it is rewritten in place; elsewhere (a log file) it is one line per
    call.

    The ETA divides the frames left by the wall-clock rate since the first line, so that it
    counts evaluations, videos and checkpoints, and not the first line's replay prefill
    (collection only) nor the compile before it; at the first line it is the training FPS's."""
    self.shown = True
    self.last.update({k: v for k, v in values.items() if v is not None})
    done = min(1.0, frames / self.total)
    now = time.time()
    elapsed = now - self.start
    if self.anchor is None:
      self.anchor = (frames, now)
    since = (frames - self.anchor[0], now - self.anchor[1])
    rate = since[0] / since[1] if since[0] > 0 and since[1] > 0 else fps
    eta = (self.total - frames) / rate if rate > 0 else float('inf')
    eta_text = f'{eta / 60:.1f} min' if math.isfinite(eta) else 'n/a'
    train = (f'{self.last_train:7.1f}' if self.last_train is not None else
             'none yet (no episode has ended)')
    parts = [f'{frames:>9,}/{self.total:,} frames', f'train return {train}']
    if self.last_eval is not None:
      parts.append(f'eval {self.last_eval:7.1f}')
    for key, name in (('train/success', 'train success'), ('eval/success', 'eval success')):
      if key in self.last:
        parts.append(f'{name} {self.last[key]:.2f}')
    parts += [f'{fps:7.1f} FPS', f'elapsed {elapsed / 60:5.1f} min', f'ETA {eta_text}']
    text = '  '.join(parts)
    if self.tty:
      bar = '#' * int(30 * done) + '-' * (30 - int(30 * done))
      sys.stderr.write(f'\r[{bar}] {text}')
    else:
      sys.stderr.write(f'{text}\n')
    sys.stderr.flush()

  @property
  def last_train(self):
    return self.last.get('train/return')

  @property
  def last_eval(self):
    return self.last.get('eval/return')

  def close(self):
    if self.shown and self.tty:
      sys.stderr.write('\n')
    if self.tb is not None:
      self.tb.close()
