"""Reading finished or running training logdirs: metrics.jsonl series, smoothing, summaries.

A run is a folder holding metrics.jsonl (train.py writes one per seed). Its config name comes
from the config.json beside it or in a parent folder (`--seeds` puts the seeds in subfolders).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from typing import NamedTuple

import numpy as np


# The official DreamerV3's walker_walk-from-pixels training-episode returns, ten seeds, as 20k-frame
# window means every 10k env frames (written by docs/dreamerv3_reference.py from its score file).
OFFICIAL_FILE = os.path.join(os.path.dirname(__file__), 'dreamerv3_walker_walk.json')
# The env frames at which the tables compare runs with the official seeds.
OFFICIAL_MARKS = (50_000, 100_000, 150_000, 200_000, 250_000, 300_000, 500_000)


class Official(NamedTuple):
  """frames [N]; returns [seeds, N]; over the seeds at each point: mean, sd (population), and
  the lowest and highest seed's return [N]."""
  frames: np.ndarray
  returns: np.ndarray
  mean: np.ndarray
  sd: np.ndarray
  low: np.ndarray
  high: np.ndarray

  def at(self, frames: int) -> int:
    """The index of the point at `frames`."""
    i = int(np.argmin(np.abs(self.frames - frames)))
    if self.frames[i] != frames:
      raise ValueError(f'{OFFICIAL_FILE}: no point at {frames} env frames')
    return i


def official() -> Official:
  with open(OFFICIAL_FILE) as f:
    data = json.load(f)
  r = np.array([data['seeds'][k] for k in sorted(data['seeds'], key=int)], np.float64)
  return Official(np.array(data['frames'], np.float64), r, r.mean(0), r.std(0), r.min(0), r.max(0))


@dataclasses.dataclass
class Run:
  path: str
  config: str                 # config name, e.g. baseline
  seed: int | None
  rows: list[dict]

  @property
  def label(self) -> str:
    return self.config if self.seed is None else f'{self.config} (seed {self.seed})'


def _read_metrics(path: str) -> list[dict]:
  rows = []
  with open(path) as f:
    lines = f.read().split('\n')
  for i, line in enumerate(lines):
    if not line.strip():
      continue
    try:
      rows.append(json.loads(line))
    except json.JSONDecodeError:
      if i >= len(lines) - 2:   # a run cut off mid-write leaves a partial last line
        warnings.warn(f'{path}:{i + 1}: partial last line skipped')
        continue
      raise ValueError(f'{path}:{i + 1}: not a JSON line') from None
  return rows


def _find_config(folder: str, stop: str) -> dict:
  folder, stop = os.path.abspath(folder), os.path.abspath(stop)
  while True:
    path = os.path.join(folder, 'config.json')
    if os.path.isfile(path):
      with open(path) as f:
        return json.load(f)
    if folder == stop or os.path.dirname(folder) == folder:
      return {}
    folder = os.path.dirname(folder)


def find_runs(paths) -> list[Run]:
  """Every run under each of `paths` (a run folder or a folder of runs), sorted by path."""
  runs = []
  for top in paths:
    if not os.path.isdir(top):
      raise FileNotFoundError(f'{top}: no such logdir')
    found = sorted(root for root, _, files in os.walk(top) if 'metrics.jsonl' in files)
    if not found:
      raise FileNotFoundError(f'{top}: no metrics.jsonl in it or below it')
    for folder in found:
      cfg = _find_config(folder, os.path.dirname(os.path.abspath(top)))
      name = cfg.get('name') or os.path.basename(os.path.abspath(top))
      rows = _read_metrics(os.path.join(folder, 'metrics.jsonl'))
      seed = rows[0].get('seed') if rows and 'seed' in rows[0] else cfg.get('run', {}).get('seed')
      runs.append(Run(folder, name, seed, rows))
  return runs


def series(run: Run, key: str):
  """(env frames, hours of training, values) of the rows where `key` has a number."""
  rows = [r for r in run.rows if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
  frames = np.array([r['env_frames'] for r in rows], np.float64)
  hours = np.array([r.get('perf/wall_s', np.nan) for r in rows], np.float64) / 3600.0
  return frames, hours, np.array([r[key] for r in rows], np.float64)


def return_key(run: Run) -> str:
  """eval/return where the run evaluated, else the training episodes' return."""
  return 'eval/return' if any(r.get('eval/return') is not None for r in run.rows) else 'train/return'


def smooth(values, weight: float = 0.8) -> np.ndarray:
  """TensorBoard's debiased exponential moving average."""
  if not 0.0 <= weight < 1.0:
    raise ValueError(f'smoothing weight {weight} must be in [0, 1)')
  out, last = np.empty(len(values)), 0.0
  for i, v in enumerate(values):
    last = weight * last + (1.0 - weight) * v
    out[i] = last / (1.0 - weight ** (i + 1))
  return out


def centred_mean(x, values, half: float = 10_000) -> np.ndarray:
  """At each x_i, the mean of the values logged within +-`half` of it: the official reference's
  window, so a run and the reference are smoothed alike. Centred, so it does not lag."""
  x, values = np.asarray(x, np.float64), np.asarray(values, np.float64)
  inside = np.abs(x[:, None] - x[None, :]) <= half
  return (inside * values[None, :]).sum(1) / inside.sum(1)


def summary(run: Run, threshold: float = 900.0) -> dict:
  """The paper's Table 1 columns for one run: final score (the last return), env frames and
  training hours at which the return first reaches `threshold`, median FPS(Pol.) and FPS(Trn.),
  trainable parameters."""
  key = return_key(run)
  frames, hours, values = series(run, key)
  hit = np.nonzero(values >= threshold)[0]
  def median(k):
    values = series(run, k)[2]
    return float(np.median(values)) if len(values) else None
  params = series(run, 'params/total')[2]
  return {
      'run': run.label, 'return_key': key,
      'final_score': float(values[-1]) if len(values) else None,
      'final_frames': int(frames[-1]) if len(frames) else None,
      'frames_to_threshold': int(frames[hit[0]]) if len(hit) else None,
      'hours_to_threshold': float(hours[hit[0]]) if len(hit) else None,
      'fps_policy': median('perf/fps_policy'), 'fps_train': median('perf/fps_train'),
      'params': int(params[-1]) if len(params) else None,
  }


def last_point(run: Run) -> tuple[int, float]:
  """(env frames, training hours) of the run's last logged return; (0, 0.0) when it logged
  none. Hours are NaN where the run logged no wall time."""
  x, hours, _ = series(run, return_key(run))
  return (int(x[-1]), float(hours[-1])) if len(x) else (0, 0.0)


def window_mean(run: Run, key: str, frames: float, half: float = 10_000):
  """The mean of `key` over the lines logged within +-`half` env frames of `frames` (the
  official reference's window); None where the run logged none there."""
  x, _, values = series(run, key)
  inside = np.abs(x - frames) <= half
  return float(values[inside].mean()) if inside.any() else None


def reference_table(runs) -> str:
  """Each run's eval and training-episode returns (means over +-10k env frames, the official
  reference's window) at OFFICIAL_MARKS, beside the official ten seeds' mean +- sd and their
  lowest seed (the official figures are training episodes)."""
  ref = official()
  rows = {}
  for r in runs:
    for key, what in (('eval/return', 'eval'), ('train/return', 'train episodes')):
      cells = [window_mean(r, key, f) for f in OFFICIAL_MARKS]
      if any(c is not None for c in cells):
        rows[f'{r.label}, {what}'] = cells
  keep = [i for i in range(len(OFFICIAL_MARKS)) if any(c[i] is not None for c in rows.values())]
  if not keep:
    return ''
  idx = [ref.at(OFFICIAL_MARKS[i]) for i in keep]
  lines = ['| return, mean over +-10k env frames | ' +
           ' | '.join(f'{OFFICIAL_MARKS[i] // 1000}k' for i in keep) + ' |',
           '| --- ' * (len(keep) + 1) + '|',
           '| DreamerV3 official, 10 seeds: mean +- sd | ' +
           ' | '.join(f'{ref.mean[j]:.0f} +- {ref.sd[j]:.0f}' for j in idx) + ' |',
           '| DreamerV3 official, lowest seed | ' +
           ' | '.join(f'{ref.low[j]:.0f}' for j in idx) + ' |']
  for label, cells in rows.items():
    lines.append(f'| {label} | ' + ' | '.join(
        '-' if cells[i] is None else f'{cells[i]:.1f}' for i in keep) + ' |')
  return '\n'.join(lines)


def by_config(summaries_and_runs) -> list[dict]:
  """Per config over its seeds: mean and std of the final score, how many seeds reached the
  threshold and their mean frames / hours to it, median FPS, parameters."""
  groups: dict[str, list[dict]] = {}
  for run, s in summaries_and_runs:
    groups.setdefault(run.config, []).append(s)
  out = []
  for config, rows in groups.items():
    finals = [r['final_score'] for r in rows if r['final_score'] is not None]
    reached = [r for r in rows if r['frames_to_threshold'] is not None]
    mean = lambda xs: float(np.mean(xs)) if xs else None
    out.append({
        'config': config, 'seeds': len(rows),
        'final_mean': mean(finals), 'final_std': float(np.std(finals)) if finals else None,
        'finals': len(finals),
        'reached': len(reached),
        'frames_to_threshold': mean([r['frames_to_threshold'] for r in reached]),
        'hours_to_threshold': mean([r['hours_to_threshold'] for r in reached]),
        'fps_policy': mean([r['fps_policy'] for r in rows if r['fps_policy'] is not None]),
        'fps_train': mean([r['fps_train'] for r in rows if r['fps_train'] is not None]),
        'params': rows[0]['params'],
    })
  return out


def sweep_outcomes(paths) -> dict[str, str]:
  """{absolute logdir: outcome} from the sweep.jsonl files under `paths` (the latest entry per
  logdir wins)."""
  outcomes = {}
  for top in paths:
    for root, _, files in os.walk(top):
      if 'sweep.jsonl' in files:
        for row in _read_metrics(os.path.join(root, 'sweep.jsonl')):
          outcomes[os.path.abspath(row['logdir'])] = row['outcome']
  return outcomes
