"""Reading training logdirs: metrics.jsonl series, centred window means, the numbers of the
paper's Table 1 per run, runs grouped into entries (a config's seeds), the official DreamerV3
reference and the KAN edge functions a run logs.

A run is a folder holding metrics.jsonl (train.py writes one per seed). Its config comes from the
config.json beside it or in a parent folder (`--seeds` puts the seeds in subfolders). A run is
named by its logdir as found (the argument given, joined with the folders below it), never by
its seed number: two folders that both hold a seed 0 are two runs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from typing import NamedTuple

import numpy as np

from mjx_kandreamer import provenance

# The official DreamerV3's walker_walk-from-pixels training-episode returns, ten seeds, as 20k-frame
# window means every 10k env frames (written by docs/dreamerv3_reference.py from its score file).
OFFICIAL_FILE = os.path.join(os.path.dirname(__file__), 'dreamerv3_walker_walk.json')
# The official file's window: the mean at f averages what was logged in [f - 10k, f + 10k].
HALF_WINDOW = 10_000
# The official file's window centres are 10k env frames apart; "frames to a level" is read on
# the same centres for our runs.
GRID = 10_000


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

  def frames_to(self, level: float) -> list:
    """Per seed, the first window centre whose mean reaches `level` (None where none does)."""
    return [first_reaching(self.frames, r, level) for r in self.returns]


def official() -> Official:
  with open(OFFICIAL_FILE) as f:
    data = json.load(f)
  r = np.array([data['seeds'][k] for k in sorted(data['seeds'], key=int)], np.float64)
  return Official(np.array(data['frames'], np.float64), r, r.mean(0), r.std(0), r.min(0), r.max(0))


@dataclasses.dataclass
class Run:
  path: str                   # the logdir as found: the argument joined with the folders below
  root: str                   # the argument it was found under
  config: str                 # config name, e.g. baseline
  seed: int | None
  rows: list[dict]
  settings: dict = dataclasses.field(default_factory=dict)   # its config.json

  @property
  def label(self) -> str:
    return self.path


class Entry(NamedTuple):
  """One line of the tables and one curve of the figures: a config's distinct seeds under one
  root, or a single run."""
  label: str
  config: str
  runs: list


def _read_metrics(path: str) -> list[dict]:
  rows = []
  with open(path) as f:
    lines = f.read().split('\n')
  for i, line in enumerate(lines):
    if not line.strip():
      continue
    try:
      row = json.loads(line)
    except json.JSONDecodeError:
      if i >= len(lines) - 2:   # a run cut off mid-write leaves a partial last line
        warnings.warn(f'{path}:{i + 1}: partial last line skipped')
        continue
      raise ValueError(f'{path}:{i + 1}: not a JSON line') from None
    if not isinstance(row, dict) or not isinstance(row.get('env_frames'), (int, float)):
      raise ValueError(f'{path}:{i + 1}: no numeric env_frames')
    rows.append(row)
  return rows


def _read_json(path: str) -> dict:
  with open(path) as f:
    try:
      data = json.load(f)
    except json.JSONDecodeError as e:
      raise ValueError(f'{path}: not JSON ({e})') from None
  if not isinstance(data, dict):
    raise ValueError(f'{path}: not a JSON object')
  return data


def _find_config(folder: str, stop: str) -> dict:
  folder, stop = os.path.abspath(folder), os.path.abspath(stop)
  while True:
    path = os.path.join(folder, 'config.json')
    if os.path.isfile(path):
      return _read_json(path)
    if folder == stop or os.path.dirname(folder) == folder:
      return {}
    folder = os.path.dirname(folder)


def find_runs(paths) -> list[Run]:
  """Every run under each of `paths` (a run folder or a folder of runs), sorted by path within
  each; a folder reached from two arguments is read once, under the first."""
  runs, seen = [], set()
  for top in paths:
    if not os.path.isdir(top):
      raise FileNotFoundError(f'{top}: no such logdir')
    found = sorted(root for root, _, files in os.walk(top) if 'metrics.jsonl' in files)
    if not found:
      raise FileNotFoundError(f'{top}: no metrics.jsonl in it or below it')
    for folder in found:
      if os.path.abspath(folder) in seen:
        continue
      seen.add(os.path.abspath(folder))
      cfg = _find_config(folder, os.path.dirname(os.path.abspath(top)))
      name = cfg.get('name') or os.path.basename(os.path.abspath(top))
      rows = _read_metrics(os.path.join(folder, 'metrics.jsonl'))
      seed = rows[0].get('seed') if rows and 'seed' in rows[0] else cfg.get('run', {}).get('seed')
      runs.append(Run(os.path.normpath(folder), os.path.normpath(top), name, seed, rows, cfg))
  return runs


def entries(runs) -> list[Entry]:
  """Runs of one config under one root are one entry when their seeds are known and distinct
  (labelled 'CONFIG: N seeds in ROOT'); otherwise, and for a lone run, each run is its own
  entry, labelled by its logdir."""
  groups: dict[tuple, list[Run]] = {}
  for run in runs:
    groups.setdefault((run.root, run.config), []).append(run)
  out = []
  for (root, config), members in groups.items():
    seeds = [r.seed for r in members]
    if len(members) > 1 and None not in seeds and len(set(seeds)) == len(seeds):
      out.append(Entry(f'{config}: {len(members)} seeds in {root}', config, members))
    else:
      out.extend(Entry(r.label, config, [r]) for r in members)
  return out


def is_metaworld(run: Run) -> bool:
  """MetaWorld Reach: config.json's env.task is metaworld_reach, or its name starts mw_reach."""
  task = run.settings.get('env', {}).get('task')
  return task == 'metaworld_reach' or (task is None and run.config.startswith('mw_reach'))


def _finite(row: dict, key: str) -> bool:
  """The row holds a finite number at `key`."""
  return isinstance(row.get(key), (int, float)) and math.isfinite(row[key])


def series(run: Run, key: str):
  """(env frames, hours of training, values) of the rows where `key` has a finite number, in
  frame order. An evaluation's own line (impl.eval_in_loop, written when its episodes end)
  counts at its parameters' frames, `eval/env_frames`, its hours interpolated between the
  training lines' perf/wall_s."""
  at = lambda r: r.get('eval/env_frames', r['env_frames'])
  rows = sorted((r for r in run.rows if _finite(r, key)), key=at)
  frames = np.array([at(r) for r in rows], np.float64)
  hours = np.array([r.get('perf/wall_s', np.nan) for r in rows], np.float64) / 3600.0
  late = np.array(['eval/env_frames' in r for r in rows], bool)
  if late.any():
    interpolated = hours_at(run, frames[late])
    hours[late] = np.nan if interpolated is None else interpolated
  return frames, hours, np.array([r[key] for r in rows], np.float64)


def centred_mean(x, values, at=None, half: float = HALF_WINDOW) -> np.ndarray:
  """At each point a of `at` (default: x itself), mean{values_i : |x_i - a| <= half}: the
  official reference's window, so a run and the reference are smoothed alike. Centred, so it
  does not lag. NaN where no value lies within the window."""
  x, values = np.asarray(x, np.float64), np.asarray(values, np.float64)
  at = x if at is None else np.asarray(at, np.float64)
  inside = np.abs(at[:, None] - x[None, :]) <= half
  count = inside.sum(1)
  with np.errstate(invalid='ignore', divide='ignore'):
    return np.where(count > 0, (inside * values[None, :]).sum(1) / count, np.nan)


def last_frames(run: Run) -> int:
  """The env frames of the run's last metrics line (0 for an empty file)."""
  return int(max((r['env_frames'] for r in run.rows), default=0))


def at_marks(run: Run, key: str, marks) -> list:
  """The centred window mean of `key` at each of `marks` the run reached (its last line at or
  past the mark); None at a mark it did not reach or where it logged no `key` within +-10k."""
  x, _, values = series(run, key)
  last = last_frames(run)
  means = centred_mean(x, values, marks)
  return [float(m) if mark <= last and np.isfinite(m) else None for mark, m in zip(marks, means)]


def first_reaching(centres, means, level: float):
  """The first of `centres` whose mean is at least `level`; None where none is."""
  hit = np.nonzero(np.asarray(means) >= level)[0]
  return int(centres[hit[0]]) if len(hit) else None


def frames_to(run: Run, key: str, level: float):
  """The first window centre (every GRID env frames, up to the run's last line) where the
  centred window mean of `key` reaches `level`, as the official seeds' are read; None if none."""
  x, _, values = series(run, key)
  centres = np.arange(GRID, last_frames(run) + 1, GRID, dtype=np.float64)
  return first_reaching(centres, centred_mean(x, values, centres), level)


def hours_to(run: Run, key: str, level: float):
  """Training hours at frames_to(run, key, level); None where it is None or the run logged no
  wall time."""
  frames = frames_to(run, key, level)
  hours = None if frames is None else hours_at(run, frames)
  return None if hours is None else float(hours)


def median(run: Run, key: str):
  """The median of `key` over the run's lines; None where it logged none."""
  values = series(run, key)[2]
  return float(np.median(values)) if len(values) else None


def minutes_per_100k(run: Run):
  """Training minutes per 100k env frames at the last line with a wall time:
  100k * perf/wall_s / env_frames / 60. The wall time counts the training calls only: the
  steps of impl.eval_in_loop's evaluations are inside them, a separate evaluation program's
  time is not."""
  frames, hours, _ = series(run, 'perf/wall_s')
  if not len(frames) or frames[-1] <= 0:
    return None
  return float(100_000 * hours[-1] * 60.0 / frames[-1])


def time_outside_calls(run: Run):
  """(seconds from the opening of the run's logs to its last training line, of them outside
  the training calls in all, before the first line, at the last line) from perf/elapsed_s minus
  perf/wall_s between consecutive lines: compiling, a separate evaluation program,
  checkpoints, the last line's drain. None where the lines lack either key or the clock
  restarts (a resumed run: each process's clock starts at its own logs)."""
  lines = [r for r in run.rows if _finite(r, 'perf/elapsed_s') and _finite(r, 'perf/wall_s')]
  if not lines:
    return None
  elapsed = np.array([r['perf/elapsed_s'] for r in lines], np.float64)
  wall = np.array([r['perf/wall_s'] for r in lines], np.float64)
  if np.any(np.diff(elapsed) < 0):
    return None
  gaps = np.diff(elapsed, prepend=0.0) - np.diff(wall, prepend=0.0)
  return float(elapsed[-1]), float(elapsed[-1] - wall[-1]), float(gaps[0]), float(gaps[-1])


def params(run: Run):
  """params/total of the run's last line that logged it; None where none did."""
  values = series(run, 'params/total')[2]
  return int(values[-1]) if len(values) else None


def card(run: Run):
  """The accelerator the run trained on, as its metric lines record it (`perf/card`, which
  train.py writes); None where they do not."""
  for row in reversed(run.rows):
    if isinstance(row.get('perf/card'), str):
      return row['perf/card']
  return None


def evaluations(run: Run) -> str:
  """Where the run's evaluations ran, from config.json's impl.eval_in_loop: 'in the calls'
  (their steps counted in FPS(Pol.) and the training time), 'separate program' (not counted;
  also a config.json from before the key, when that was the only kind), or 'none'
  (run.eval_every = 0)."""
  if not run.settings.get('run', {}).get('eval_every', 1):
    return 'none'
  return 'in the calls' if run.settings.get('impl', {}).get('eval_in_loop') else 'separate program'


def commits(run: Run):
  """The code the run trained with, from config.json's `code` (provenance.segments): short
  commits (provenance.short), a later stretch with the frames it starts at ('605b065, then
  1a2b3c4 from 120,000'); None where not recorded."""
  code = run.settings.get('code')
  if not isinstance(code, list) or not code:
    return None
  names = [provenance.short(part) if i == 0 else
           f'{provenance.short(part)} from {int(part.get("from_env_frames", 0)):,}'
           for i, part in enumerate(code)]
  return ', then '.join(names)


def hours_at(run: Run, frames):
  """Training hours at `frames`, interpolated between the training lines' perf/wall_s (an
  evaluation's own line is left out); None where the run logged no wall time."""
  lines = [r for r in run.rows if 'eval/env_frames' not in r and _finite(r, 'perf/wall_s')]
  lines.sort(key=lambda r: r['env_frames'])
  if not lines:
    return None
  return np.interp(frames, [r['env_frames'] for r in lines],
                   [r['perf/wall_s'] / 3600.0 for r in lines])


def seed_mean(runs, key: str, least: int | None = None):
  """(frames, mean, sd, have) over the seeds' centred window means m_s of `key`: at every frame
  f any seed logged `key` at where at least `least` seeds (default: all) have a value within
  +-10k (have[s, f]), mean_f = (1/n_f) sum_s m_s(f) over those n_f seeds and sd_f their
  population sd. Empty arrays where no frame has that many."""
  data = [series(r, key) for r in runs]
  least = len(runs) if least is None else least
  if sum(len(d[0]) > 0 for d in data) < max(least, 1):
    return np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((len(runs), 0), bool)
  at = np.unique(np.concatenate([d[0] for d in data]))
  means = np.stack([centred_mean(d[0], d[2], at) if len(d[0]) else np.full(len(at), np.nan)
                    for d in data])
  have = np.isfinite(means)
  keep = have.sum(0) >= least
  means, have = np.where(have, means, 0.0)[:, keep], have[:, keep]
  n = have.sum(0)
  mean = means.sum(0) / n
  sd = np.sqrt((have * (means - mean) ** 2).sum(0) / n)
  return at[keep], mean, sd, have


KAN_FUNCTIONS = 'kan_functions.jsonl'    # a KAN run's edge functions (probe.py writes them)
PROBED = ('reward', 'continue', 'actor')   # modules whose first KAN layer the file holds
KAN_KINDS = ('kan', 'fastkan')              # model.MODULE.kind of a KAN or FastKAN stack


def probed_modules(run: Run) -> list[str]:
  """The PROBED modules that the run's config.json makes KAN or FastKAN stacks: those its
  kan_functions.jsonl holds a layer of."""
  model = run.settings.get('model', {})
  return [m for m in PROBED if model.get(m, {}).get('kind') in KAN_KINDS]


def read_kan_functions(run: Run):
  """The run's kan_functions.jsonl, one line per evaluation, sorted by env frames:
  [{'env_frames': int, 'layers': {name: {'x': [G], 'edges': [[in, out]] (E), 'phi': [E][G],
  'output_var': [E]}}}]; None where the run has no such file."""
  path = os.path.join(run.path, KAN_FUNCTIONS)
  if not os.path.isfile(path):
    return None
  evals = _read_metrics(path)
  for i, line in enumerate(evals):
    layers = line.get('layers')
    if not isinstance(layers, dict) or not layers:
      raise ValueError(f'{path}: evaluation {i + 1}: no layers')
    for name, layer in layers.items():
      _check_kan_layer(f'{path}: evaluation {i + 1}: layer {name}', layer)
  return sorted(evals, key=lambda e: e['env_frames'])


def _check_kan_layer(where: str, layer) -> None:
  for key in ('x', 'edges', 'phi', 'output_var'):
    if not isinstance(layer, dict) or not isinstance(layer.get(key), list):
      raise ValueError(f'{where}: no list {key}')
  grid, edges = len(layer['x']), len(layer['edges'])
  if len(layer['phi']) != edges or len(layer['output_var']) != edges:
    raise ValueError(f'{where}: {edges} edges but {len(layer["phi"])} phi and '
                     f'{len(layer["output_var"])} output_var')
  if any(not isinstance(e, list) or len(e) != 2 for e in layer['edges']):
    raise ValueError(f'{where}: an edge that is not [in_index, out_index]')
  if any(not isinstance(p, list) or len(p) != grid for p in layer['phi']):
    raise ValueError(f'{where}: a phi whose length is not that of x ({grid})')


def sweep_outcomes(paths) -> dict[str, str]:
  """{absolute logdir: outcome} from the sweep.jsonl files under `paths` (the latest entry per
  logdir wins)."""
  outcomes = {}
  for top in paths:
    for root, _, files in os.walk(top):
      if 'sweep.jsonl' in files:
        path = os.path.join(root, 'sweep.jsonl')
        with open(path) as f:
          for i, line in enumerate(f):
            if line.strip():
              row = _sweep_row(path, i, line)
              outcomes[os.path.abspath(row['logdir'])] = row['outcome']
  return outcomes


def _sweep_row(path: str, i: int, line: str) -> dict:
  try:
    row = json.loads(line)
  except json.JSONDecodeError:
    raise ValueError(f'{path}:{i + 1}: not a JSON line') from None
  if not isinstance(row, dict) or 'logdir' not in row or 'outcome' not in row:
    raise ValueError(f'{path}:{i + 1}: no logdir or outcome')
  return row
