"""Writes mjx_kandreamer/dreamerv3_walker_walk.json: the official DreamerV3's walker_walk-from-
pixels training-episode returns, per seed, as means over 20k-frame windows every 10k frames.

  python docs/dreamerv3_reference.py PATH/TO/dmc_vision-dreamerv3.json.gz

The score file is `scores/dmc_vision-dreamerv3.json.gz` of github.com/danijar/dreamerv3 (read at
commit 2411f7d): one entry per task and seed with `xs` (env frames) and `ys` (the return of each
training episode, sampled actions, logged as episodes end). The window mean at f averages the
episodes ending in [f - 10k, f + 10k]; report.py draws the ten seeds' mean +- sd and the slowest
and fastest seed from it.
"""
import gzip
import json
import os
import sys

import numpy as np

TASK = 'dmc_walker_walk'
HALF_WINDOW = 10_000
STEP = 10_000


def window_means(xs, ys, centres):
  xs, ys = np.asarray(xs, np.float64), np.asarray(ys, np.float64)
  out = []
  for f in centres:
    m = (xs >= f - HALF_WINDOW) & (xs <= f + HALF_WINDOW)
    out.append(round(float(ys[m].mean()), 1) if m.any() else None)
  return out


def main(path):
  with gzip.open(path, 'rt') as f:
    entries = [e for e in json.load(f) if e['task'] == TASK and e['method'] == 'dreamerv3']
  if len(entries) != 10:
    raise SystemExit(f'{path}: expected 10 seeds of {TASK}, found {len(entries)}')
  last = min(max(e['xs']) for e in entries)
  centres = list(range(STEP, int(last) - HALF_WINDOW + 1, STEP))
  out = {
      'source': 'github.com/danijar/dreamerv3 scores/dmc_vision-dreamerv3.json.gz (commit 2411f7d), '
                'task dmc_walker_walk',
      'what': 'training-episode return (sampled actions), mean over episodes ending within '
              f'+-{HALF_WINDOW} env frames of each entry of frames',
      'frames': centres,
      'seeds': {str(e['seed']): window_means(e['xs'], e['ys'], centres)
                for e in sorted(entries, key=lambda e: e['seed'])},
  }
  dest = os.path.join(os.path.dirname(__file__), '..', 'mjx_kandreamer', 'dreamerv3_walker_walk.json')
  with open(dest, 'w') as f:
    json.dump(out, f, separators=(',', ':'))
    f.write('\n')
  print(f'wrote {os.path.normpath(dest)}: {len(centres)} points x {len(entries)} seeds')


if __name__ == '__main__':
  if len(sys.argv) != 2:
    raise SystemExit(__doc__)
  main(sys.argv[1])
