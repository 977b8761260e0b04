"""Figures and tables of training runs beside the paper's Table 1 and the official DreamerV3.

  python report.py docs/runs --out docs/figures --results docs/RESULTS.md
  python report.py runs/baseline-seed0 runs/fkan_pred --out report --no-reference

Each argument is a run folder (with metrics.jsonl) or a folder of runs. A run is labelled by its
logdir as found; the distinct seeds of one config under one argument are averaged into one entry
(mean +- sd over seeds, each seed listed), and two runs of one config and seed are two entries.

Every return and success rate is the mean over the lines logged within +-10k env frames of the
point it is drawn or tabled at (runs.centred_mean), the window of the official DreamerV3 file,
whose returns are training episodes: so our training episodes (train/return) are compared with
it, and eval (eval/return: sampled actions of the policy of the moment on separate
environments) is shown beside them, labelled.

Writes into --out:
- return_vs_frames.png, return_vs_hours.png, losses.png: every walker_walk run (training episodes
  with the official ten seeds' band, and eval; the time axis counts training calls, in minutes
  for runs under 2 h; the five losses);
- GROUP_return_vs_frames.png, GROUP_return_vs_hours.png, GROUP_losses.png for each of the paper's
  groups that has runs (baseline; prediction; actor-critic; vision), each with the baseline and
  the official band; a group that would draw exactly every walker_walk run uses the files above;
- metaworld_vs_frames.png: success rate and return of the MetaWorld Reach runs;
- kan_functions_LABEL.png for each run with a kan_functions.jsonl: its KAN edges' phi(x) (FILE
  names the runs whose config makes a probed module KAN or FastKAN but that have no such file);
- table.md: the tables (also printed), unless --results FILE is given: then FILE gets them, with
  the paper's Table 1 beside them, the figures, and a reading section: the text between
  READING's two markers in an existing FILE is kept verbatim.
Needs matplotlib (`pip install -e '.[plot]'`).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from typing import NamedTuple

import numpy as np

from mjx_kandreamer import runs as runs_lib

LOSSES = ('loss/image', 'loss/reward', 'loss/continue', 'loss/policy', 'loss/value')
LOSS_UNITS = {'loss/image': 'squared error, summed over pixels', 'loss/reward': 'NLL (nats)',
              'loss/continue': 'NLL (nats)', 'loss/policy': 'REINFORCE loss',
              'loss/value': 'NLL (nats)'}
WINDOW = '+-10k-frame centred window mean'
CAPTION = ('Bold: the mean of the values logged within +-10k env frames of each point (centred). '
           "Several seeds: each seed's faint, their mean bold with a +-1 sd band (dashed where a short "
           'seed has stopped: the mean of the seeds that got there). One run: its logged values faint.')

WALKER_KEYS = (('train/return', 'training-episode return (sampled actions)'),
               ('eval/return', 'eval return (separate envs)'))
MW_SUCCESS = (('train/success', 'training-episode success rate'),
              ('eval/success', 'eval success rate (separate envs)'))
MW_KEYS = MW_SUCCESS + (('train/return', 'training-episode return'),
                        ('eval/return', 'eval return (separate envs)'))
# Env frames at which the tables give window means, and the levels they time.
MARKS = (100_000, 150_000, 200_000, 250_000)
LEVELS = (600, 800, 900)
MW_MARKS = (50_000, 100_000, 150_000, 200_000)  # Appendix C's runs: 200k env frames each
MW_LEVEL = 0.9
# The paper's budget (Sec. 4.1: the final score after 1.1M env steps) and ours.
PAPER_FRAMES, OUR_FRAMES = 1_100_000, MARKS[-1]

# The paper's comparison groups (Figs. 1-4): each is drawn with the baseline.
GROUPS = (('baseline', ('baseline',)), ('prediction', ('fkan_pred', 'kan_pred')),
          ('actor-critic', ('fkan_ac', 'kan_ac')), ('vision', ('fkan_vis', 'kan_vis')))


class Paper(NamedTuple):
  model: str
  score: int            # final score after 1.1M env steps
  fps_policy: int       # FPS (Pol.), env steps per second
  fps_train: str        # FPS (Trn.), training throughput
  params: str
  steps_to_900: str     # env steps at which the smoothed return first exceeds 900
  hours_to_900: str


# The paper's Table 1 (tab:component_ablation, on an A800): final score, FPS (Pol.), FPS (Trn.),
# parameters; and from its text, Sec. 4.3.1 "Sample Efficiency and Convergence" the env steps
# and Sec. 4.3.2 (wall-clock efficiency) the hours at which each model first reaches 900.
PAPER = {
    'baseline': Paper('Baseline', 977, 62, '15.9k', '10.49M', '~250k', '~1.1 h'),
    'fkan_pred': Paper('FKAN-Pred', 951, 61, '15.5k', '10.51M', '220k', '< 1 h'),
    'kan_pred': Paper('KAN-Pred', 965, 45, '11.5k', '10.45M', '~250k', '~1.5 h'),
    'fkan_ac': Paper('FKAN-AC', 964, 57, '14.5k', '10.47M', '~520k', '~2.5 h'),
    'kan_ac': Paper('KAN-AC', 957, 31, '7.8k', '10.48M', '~900k', '> 8 h'),
    'fkan_vis': Paper('FKAN-Vis.', 950, 89, '22.8k', '10.51M', '~750k', '~2.5 h'),
    'kan_vis': Paper('KAN-Vis.', 940, 72, '18.5k', '10.40M', '~930k', '~3.5 h'),
}
READING = ('<!-- reading -->', '<!-- /reading -->')
REACHED = 'reached by {k} of {n} seeds'      # a frames-to cell where only some seeds got there
MAX_EDGE_PANELS = 48
# What a probed layer's curve is (mjx_kandreamer/probe.py), by the module's kind.
EDGE_CURVES = {
    'kan': 'phi(x) = w_b silu(x) + w_s sum_j c_j B_j(x), the whole edge',
    'fastkan': 'the RBF branch sum_k w_k exp(-((u - mu_k)/h)^2) at the normalised input '
               'u = RMSNorm(x) (the base branch adds a linear map of silu(x))'}


# --- figures ---------------------------------------------------------------------------------

def run_colours(entries):
  """{label: colour}: one colour of matplotlib's cycle per run, in the entries' order."""
  import matplotlib.pyplot as plt
  cycle = plt.rcParams['axes.prop_cycle'].by_key()['color']
  return {e.label: cycle[i % len(cycle)] for i, e in enumerate(entries)}


def _time_unit(entries):
  """('minutes', 60) where every run's training time is under two hours, else ('hours', 1)."""
  hours = [runs_lib.hours_at(r, runs_lib.last_frames(r)) for e in entries for r in e.runs]
  longest = max((float(h) for h in hours if h is not None), default=0.0)
  return ('minutes', 60.0) if longest < 2.0 else ('hours', 1.0)


def _x(run, frames, unit):
  """`frames` on the axis: env frames, or with `unit` (name, scale) the run's training time."""
  if unit is None:
    return frames
  hours = runs_lib.hours_at(run, frames)
  return None if hours is None else hours * unit[1]


def _draw_entry(ax, entry, key, colour, unit):
  """A lone run's logged values faint and their window mean bold; several seeds' window means
  faint, their seed mean bold with a +-1 sd band."""
  if len(entry.runs) == 1:
    _draw_run(ax, entry.runs[0], key, colour, unit, entry.label)
  else:
    _draw_seeds(ax, entry, key, colour, unit)


def _draw_run(ax, run, key, colour, unit, label):
  frames, _, y = runs_lib.series(run, key)
  x = _x(run, frames, unit)
  if not len(y) or x is None:
    return
  marker = 'o' if len(y) <= 30 else None        # a short run's points stay visible
  ax.plot(x, y, color=colour, alpha=0.3, linewidth=0.8, marker=marker, markersize=3)
  ax.plot(x, runs_lib.centred_mean(frames, y), color=colour, linewidth=1.8, marker=marker,
          markersize=4, label=label)


def _draw_seeds(ax, entry, key, colour, unit):
  """Each seed's window means faint; their mean bold with a +-1 sd band where every seed has a
  value, dashed (with a fainter band) where two or more do but not all: the seeds that got
  there, once a short seed has stopped."""
  for run in entry.runs:
    frames, _, y = runs_lib.series(run, key)
    x = _x(run, frames, unit)
    if len(y) and x is not None:
      ax.plot(x, runs_lib.centred_mean(frames, y), color=colour, alpha=0.35, linewidth=0.8)
  frames, mean, sd, have = runs_lib.seed_mean(entry.runs, key, least=2)
  xs = [_x(r, frames, unit) for r in entry.runs]
  if not len(frames) or any(x is None for x in xs):
    return
  x = (np.stack(xs) * have).sum(0) / have.sum(0)   # on a time axis, the seeds' mean time there
  whole = have.all(0)
  if whole.any():
    _mean_line(ax, x, mean, sd, whole, colour, '-', 0.2, f'{entry.label}: mean, band +-1 sd')
  if not whole.all():               # one point either side, so that the two lines meet
    near = ~whole | np.r_[~whole[1:], False] | np.r_[False, ~whole[:-1]]
    _mean_line(ax, x, mean, sd, near, colour, '--', 0.1,
               f'{entry.label}: mean of the seeds that got there (dashed)')


def _mean_line(ax, x, mean, sd, where, colour, style, band, label):
  ax.fill_between(x, mean - sd, mean + sd, where=where, color=colour, alpha=band, linewidth=0)
  ax.plot(x, np.where(where, mean, np.nan), color=colour, linewidth=1.8, linestyle=style,
          label=label)


def _reference(ax, xmax: float) -> None:
  """The official ten seeds' mean with a +-1 sd band and their lowest and highest seed, through
  the first window centre past `xmax`; nothing where no centre lies within [0, xmax]."""
  ref = runs_lib.official()
  inside = int((ref.frames <= xmax).sum())
  if not inside:
    return
  k = slice(0, min(inside + 1, len(ref.frames)))
  x = ref.frames[k]
  ax.fill_between(x, (ref.mean - ref.sd)[k], (ref.mean + ref.sd)[k], color='black', alpha=0.12,
                  linewidth=0, label='DreamerV3 official, training episodes: 10-seed mean +- 1 sd')
  ax.plot(x, ref.mean[k], color='black', linewidth=1.2)
  ax.plot(x, ref.low[k], color='black', linestyle=':', linewidth=0.9,
          label='DreamerV3 official: lowest / highest seed')
  ax.plot(x, ref.high[k], color='black', linestyle=':', linewidth=0.9)


def _finish(ax, empty: str, loc: str = 'lower right') -> None:
  """A legend of what the axes draw, or `empty` in their middle where they draw nothing."""
  if ax.get_legend_handles_labels()[0]:
    ax.legend(fontsize=6, loc=loc)
  else:
    ax.text(0.5, 0.5, empty, transform=ax.transAxes, ha='center', va='center', fontsize=9)
  ax.grid(alpha=0.3)


def _panel(ax, entries, key, what, colours, unit, reference, xmax):
  """One measure of every entry against env frames (with the official band where `reference`),
  or against training time."""
  for e in entries:
    _draw_entry(ax, e, key, colours[e.label], unit)
  if unit is None:
    if reference:
      _reference(ax, xmax)
    ax.set_xlim(0, xmax)          # the axis spans our runs; the reference is clipped to them
    _frames_axis(ax)
  else:
    ax.set_xlabel(f'training {unit[0]} (time in the training calls)')
  ax.set_ylabel(f'{what}\n{WINDOW}', fontsize=8)
  _finish(ax, f'no {key} logged')


def k_ticks(value, _=None) -> str:
  """Env frames as 250k, or as plain numbers below 10k (a short CPU run's ticks)."""
  return f'{value / 1000:.0f}k' if abs(value) >= 10_000 or value == 0 else f'{value:,.0f}'


def _frames_axis(ax) -> None:
  ax.xaxis.set_major_formatter(k_ticks)
  ax.set_xlabel('env frames')


def _xmax(entries) -> float:
  return 1.05 * max([runs_lib.last_frames(r) for e in entries for r in e.runs] + [1])


def measure_figure(entries, keys, colours, by_time, reference, title):
  """(figure, axes): one panel per (key, what) of `keys`, against env frames or training time;
  `reference` draws the official band in the training-episode return's panel."""
  import matplotlib.pyplot as plt
  cols = min(len(keys), 2)
  rows = math.ceil(len(keys) / cols)
  fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 4 * rows + 0.4), squeeze=False)
  unit = _time_unit(entries) if by_time else None
  for ax, (key, what) in zip(axes.flat, keys):
    _panel(ax, entries, key, what, colours, unit, reference and key == 'train/return',
           _xmax(entries))
    ax.set_title(what if key != 'eval/return' or not reference else
                 f'{what}: the official file has none', fontsize=9)
  fig.suptitle(title, fontsize=10)
  fig.text(0.5, 0.01, CAPTION, ha='center', fontsize=7, wrap=True)
  fig.tight_layout(rect=(0, 0.04, 1, 1))
  return fig, axes


def loss_figure(entries, colours, title):
  """(figure, axes): the five losses of every run against env frames, logged values faint and
  their window mean bold."""
  import matplotlib.pyplot as plt
  fig, axes = plt.subplots(1, len(LOSSES), figsize=(3.6 * len(LOSSES), 3.4))
  for ax, key in zip(axes, LOSSES):
    for e in entries:
      for i, run in enumerate(e.runs):
        frames, _, y = runs_lib.series(run, key)
        if len(y):
          ax.plot(frames, y, color=colours[e.label], alpha=0.25, linewidth=0.7)
          ax.plot(frames, runs_lib.centred_mean(frames, y), color=colours[e.label],
                  linewidth=1.5, label=e.label if i == 0 else None)
    if key == 'loss/image':
      ax.set_yscale('log')
    ax.set_title(key.split('/')[1] + (' (log scale)' if key == 'loss/image' else ''), fontsize=9)
    _frames_axis(ax)
    ax.set_ylabel(f'{LOSS_UNITS[key]}\n{WINDOW}', fontsize=7)
    _finish(ax, f'no {key} logged', 'upper right')
  fig.suptitle(f'{title}. Bold: the mean of the losses logged within +-10k env frames of each '
               'point (centred); faint: logged values.', fontsize=9)
  fig.tight_layout()
  return fig, axes


def _kan_curves(evals) -> dict:
  """{(layer, (in, out)): [(env frames, x, phi, output_var) per evaluation that logged it]}, in
  the order of first appearance, layers by name."""
  curves = {}
  for ev in evals:
    for name, layer in sorted(ev['layers'].items()):
      for edge, phi, var in zip(layer['edges'], layer['phi'], layer['output_var']):
        curves.setdefault((name, tuple(edge)), []).append((ev['env_frames'], layer['x'], phi, var))
  return curves


def edge_caption(run, layers) -> str:
  """What the curves of `layers` (names 'module/index') are, per module kind in the run's
  config.json (model.MODULE.kind)."""
  modules = list(dict.fromkeys(name.split('/')[0] for name in layers))
  model = run.settings.get('model', {})
  kinds = {m: model.get(m, {}).get('kind') for m in modules}
  parts = []
  for kind in dict.fromkeys(kinds.values()):
    names = ', '.join(m for m in modules if kinds[m] == kind)
    what = EDGE_CURVES.get(kind, 'the curve as logged (config.json names no kind for it)')
    parts.append(f'{names} ({kind or "kind unknown"}): {what}')
  return 'Curves: ' + '; '.join(parts) + '.' + _inputs_caption(model)


def _inputs_caption(model: dict) -> str:
  """Which input indices are the deterministic and the one-hot stochastic state (the heads'
  and actor's input, concat(deter, flat stoch)), where config.json gives the sizes."""
  if not all(isinstance(model.get(k), int) for k in ('deter', 'stoch', 'classes')):
    return ''
  d, n = model['deter'], model['stoch'] * model['classes']
  return (f' Inputs 0-{d - 1}: the deterministic state; {d}-{d + n - 1}: the stochastic '
          'state, one-hot (an edge from one is evaluated at 0 and 1 only).')


def kan_figure(run, evals):
  """(figure, axes): one panel per (layer, edge) of the run's kan_functions.jsonl, phi(x) of
  each evaluation coloured light (early) to dark (late); at most MAX_EDGE_PANELS panels, the
  edges of largest output variance at the last evaluation that logged them."""
  import matplotlib
  import matplotlib.pyplot as plt
  curves = _kan_curves(evals)
  keys = sorted(curves, key=lambda k: -curves[k][-1][3])[:MAX_EDGE_PANELS]
  keys.sort(key=list(curves).index)
  cols = min(6, len(keys))
  rows = math.ceil(len(keys) / cols)
  fig, axes = plt.subplots(rows, cols, figsize=(2.3 * cols + 1.2, 1.9 * rows + 0.7), squeeze=False)
  first, last = evals[0]['env_frames'], evals[-1]['env_frames']
  norm = matplotlib.colors.Normalize(first, last if last > first else first + 1)
  blues = matplotlib.colormaps['Blues']
  cmap = matplotlib.colors.ListedColormap(blues(np.linspace(0.3, 1.0, 256)))
  for ax, key in zip(axes.flat, keys):
    for frames, x, phi, _ in curves[key]:
      ax.plot(x, phi, color=cmap(norm(frames)), linewidth=1.0)
    ax.set_title(f'{key[0]} edge {key[1][0]}->{key[1][1]}', fontsize=7)
    ax.tick_params(labelsize=6)
  for ax in axes.flat[len(keys):]:
    ax.axis('off')
  shown = '' if len(keys) == len(curves) else (
      f'; {len(keys)} of {len(curves)} edges, those of largest output variance')
  fig.suptitle(f'{run.label}: KAN edge functions phi(x), one curve per evaluation{shown}',
               fontsize=9)
  fig.text(0.46, 0.01, edge_caption(run, [k[0] for k in keys]), ha='center', fontsize=7,
           wrap=True)
  fig.tight_layout(rect=(0, 0.05, 0.92, 0.96))
  bar = fig.colorbar(matplotlib.cm.ScalarMappable(norm, cmap), ax=axes.ravel().tolist(),
                     fraction=0.03)
  bar.set_label('env frames at the evaluation', fontsize=8)
  bar.ax.yaxis.set_major_formatter(k_ticks)
  return fig, axes


def _slug(label: str) -> str:
  return re.sub(r'[^A-Za-z0-9._-]+', '_', label).strip('_')


def _save(fig, out, name, dpi, written):
  import matplotlib.pyplot as plt
  fig.savefig(os.path.join(out, name), dpi=dpi)
  plt.close(fig)
  written.append(name)


def _walker_figures(entries, prefix, title, colours, reference, out, written):
  """The frames, time and loss figures of `entries`; their file names."""
  names = [f'{prefix}return_vs_frames.png', f'{prefix}return_vs_hours.png', f'{prefix}losses.png']
  for by_time, name in ((False, names[0]), (True, names[1])):
    fig, _ = measure_figure(entries, WALKER_KEYS, colours, by_time, reference, title)
    _save(fig, out, name, 90, written)
  _save(loss_figure(entries, colours, title)[0], out, names[2], 80, written)
  return names


def _by_task(entries):
  """(walker_walk entries, MetaWorld Reach entries)."""
  mw = [runs_lib.is_metaworld(e.runs[0]) for e in entries]
  return [e for e, m in zip(entries, mw) if not m], [e for e, m in zip(entries, mw) if m]


def write_figures(entries, kan, out, reference):
  """Every figure into `out`: ({section: [file names]}, [every file written])."""
  colours = run_colours(entries)
  walker, mw = _by_task(entries)
  sections, written = {}, []
  if walker:
    every = _walker_figures(walker, '', 'walker_walk: every run', colours, reference, out, written)
    for group, configs in GROUPS:
      if not any(e.config in configs for e in walker):
        continue
      drawn = [e for e in walker if e.config == 'baseline' or e.config in configs]
      sections[group] = every if drawn == walker else _walker_figures(
          drawn, f'{group}_', f'walker_walk: {group}', colours, reference, out, written)
  if mw:
    fig, _ = measure_figure(mw, MW_KEYS, colours, False, False, 'MetaWorld Reach')
    _save(fig, out, 'metaworld_vs_frames.png', 90, written)
    sections['MetaWorld Reach'] = ['metaworld_vs_frames.png']
  for run, evals in kan:
    name = f'kan_functions_{_slug(run.label)}.png'
    _save(kan_figure(run, evals)[0], out, name, 80, written)
    sections.setdefault('KAN edge functions', []).append(name)
  return sections, written


# --- tables ----------------------------------------------------------------------------------

def _k(frames) -> str:
  return f'{frames / 1000:.0f}k'


def _cell(values, fmt, missing='-', some='{k} of {n} seeds') -> str:
  """A cell from per-seed values (None where a seed has none): one value, or mean +- sd
  (population, as the official's) over several, `some` in brackets when only k of n have one."""
  have = [v for v in values if v is not None]
  if not have:
    return missing
  text = fmt(have[0]) if len(set(have)) == 1 else f'{fmt(np.mean(have))} +- {fmt(np.std(have))}'
  return text if len(have) == len(values) else f'{text} ({some.format(k=len(have), n=len(values))})'


def _markdown(head, rows) -> str:
  lines = ['| ' + ' | '.join(head) + ' |', '| --- ' * len(head) + '|']
  return '\n'.join(lines + ['| ' + ' | '.join(str(c) for c in r) + ' |' for r in rows])


def _run_name(run) -> str:
  return run.label if run.seed is None else f'{run.label} (seed {run.seed})'


def _per_seed(entry, row):
  """`row(name, runs)` for the entry (its mean over seeds) and then for each of its seeds."""
  if len(entry.runs) == 1:
    return [row(_run_name(entry.runs[0]), entry.runs)]
  return [row(f'{entry.label}: mean +- sd', entry.runs)] + [row(_run_name(r), [r])
                                                           for r in entry.runs]


def _last_frames(runs) -> tuple[int, str]:
  """The env frames of the runs' last lines: (the lowest, as one number or lowest - highest)."""
  last = [runs_lib.last_frames(r) for r in runs]
  lo, hi = min(last), max(last)
  return lo, (f'{lo:,}' if lo == hi else f'{lo:,} - {hi:,}')


def _last_cell(runs, goal) -> str:
  """The env frames of the runs' last lines, marked where one stopped short of `goal`."""
  lowest, text = _last_frames(runs)
  return text + (f' (short of {_k(goal)})' if lowest < goal else '')


def _official_rows(marks, levels):
  ref = runs_lib.official()
  idx = [ref.at(m) for m in marks]
  reach = [ref.frames_to(level) for level in levels]
  what = 'training episodes (sampled)'
  return [
      ['DreamerV3 official', '10 seeds: mean +- sd', what,
       *[f'{ref.mean[i]:.1f} +- {ref.sd[i]:.1f}' for i in idx],
       *[_cell(r, _k, 'not reached', REACHED) for r in reach], f'{ref.frames[-1]:,.0f}'],
      ['DreamerV3 official', 'range over the 10 seeds', what,
       *[f'{ref.low[i]:.1f} - {ref.high[i]:.1f}' for i in idx],
       *[f'{_k(min(r))} - {_k(max(r))}' if None not in r else '-' for r in reach], '-']]


def _measure_row(entry, name, runs, key, what, marks, levels, fmt):
  at = [runs_lib.at_marks(r, key, marks) for r in runs]
  return [entry.config, name, what, *[_cell([a[i] for a in at], fmt) for i in range(len(marks))],
          *[_cell([runs_lib.frames_to(r, key, v) for r in runs], _k, 'not reached', REACHED)
            for v in levels], _last_cell(runs, marks[-1])]


def measure_table(entries, keys, marks, levels, fmt, level_name, official=False) -> str:
  """Per entry and seed and key: window means at `marks`, the frames to each of `levels`, the
  last env frame; the official ten seeds first where `official`."""
  head = ['config', 'runs', 'measure', *[_k(m) for m in marks],
          *[f'frames to {level_name(v)}' for v in levels], 'last env frame']
  rows = _official_rows(marks, levels) if official else []
  for e in entries:
    for key, what in keys:
      if any(len(runs_lib.series(r, key)[0]) for r in e.runs):
        rows += _per_seed(e, lambda name, runs, key=key, what=what: _measure_row(
            e, name, runs, key, what, marks, levels, fmt))
  return _markdown(head, rows)


def timed(runs, per_run, fmt, missing='-', some='{k} of {n} seeds') -> str:
  """A cell of a speed (FPS, minutes, hours), pooled over runs only on one recorded card, since
  timings compare only on one card: where the runs' cards differ, one part per card, each
  naming its card and seeds (a run whose card is not recorded stands alone)."""
  groups = {}
  for r in runs:
    groups.setdefault(runs_lib.card(r) or id(r), []).append(r)
  if len(groups) == 1:
    return _cell([per_run(r) for r in runs], fmt, missing, some)
  parts = []
  for card, group in groups.items():
    name = card if isinstance(card, str) else 'card not recorded'
    seeds = f'{len(group)} seed{"s" if len(group) > 1 else ""}'
    parts.append(f'{_cell([per_run(r) for r in group], fmt, missing, some)} ({name}: {seeds})')
  return '; '.join(parts)


def _speed_row(entry, name, runs, outcomes):
  cards = sorted({runs_lib.card(r) or 'card not recorded' for r in runs})
  code = sorted({runs_lib.commits(r) or 'not recorded' for r in runs})
  cells = [entry.config, name,
           timed(runs, lambda r: runs_lib.median(r, 'perf/fps_policy'), '{:.1f}'.format),
           timed(runs, lambda r: runs_lib.median(r, 'perf/fps_train'), '{:,.0f}'.format),
           ', '.join(cards), '; '.join(code),
           ', '.join(sorted({runs_lib.evaluations(r) for r in runs})),
           timed(runs, runs_lib.minutes_per_100k, '{:.2f}'.format),
           _start_to_end(runs),
           _cell([runs_lib.params(r) for r in runs], '{:,.0f}'.format)]
  if outcomes:
    cells.append(_outcome(runs[0], outcomes) if len(runs) == 1 else '-')
  return cells


def _start_to_end(runs) -> str:
  """One run's minutes from its start to its last line and its seconds outside the training
  calls (runs_lib.time_outside_calls): in all / before the first line / at the last; '-' for
  several (their last lines are at different frames, so a mean would mix budgets)."""
  t = runs_lib.time_outside_calls(runs[0]) if len(runs) == 1 else None
  return '-' if t is None else f'{t[0] / 60:.1f} ({t[1]:.0f} / {t[2]:.0f} / {t[3]:.0f})'


def speed_table(entries, outcomes=None) -> str:
  """Per entry and seed: median FPS(Pol.) and FPS(Trn.), the card, the code's commit, where
  its evaluations ran (runs_lib.evaluations), training minutes per 100k env frames, minutes
  from the start to the last line with the time outside the calls, parameters; with
  `outcomes` ({abs logdir: outcome}) sweep.py's outcome."""
  head = ['config', 'runs', 'FPS(Pol.), median', 'FPS(Trn.), median', 'card', 'commit',
          'evaluations', 'training minutes per 100k env frames',
          'minutes from start to last line (s outside the training calls: all / before the '
          'first line / at the last line)', 'parameters']
  if outcomes:
    head.append('sweep outcome')
  rows = []
  for e in entries:
    rows += _per_seed(e, lambda name, runs, e=e: _speed_row(e, name, runs, outcomes))
  return _markdown(head, rows)


def _outcome(run, outcomes) -> str:
  """sweep.py's outcome of the run; a --seeds program's seedN folders share their parent's."""
  path = os.path.abspath(run.path)
  return outcomes.get(path) or outcomes.get(os.path.dirname(path)) or '-'


def _at_last_mark(entry) -> str:
  """The entry's training-episode return at the last of MARKS some seed reached, and where;
  where no seed reached the first mark, the frames its runs stopped at."""
  at = [runs_lib.at_marks(r, 'train/return', MARKS) for r in entry.runs]
  for i in reversed(range(len(MARKS))):
    values = [a[i] for a in at]
    if any(v is not None for v in values):
      return f'{_cell(values, "{:.1f}".format)} at {_k(MARKS[i])}'
  return f'no mark reached (its last line at {_last_frames(entry.runs)[1]} frames)'


def _ours(entry) -> list:
  """The entry's cells of the paper's columns: training-episode return at the last mark,
  FPS(Pol.), FPS(Trn.), frames and training hours to 900 (training episodes), parameters."""
  runs = entry.runs
  return [_at_last_mark(entry),
          timed(runs, lambda r: runs_lib.median(r, 'perf/fps_policy'), '{:.1f}'.format),
          timed(runs, lambda r: runs_lib.median(r, 'perf/fps_train'), '{:,.0f}'.format),
          _cell([runs_lib.frames_to(r, 'train/return', 900) for r in runs], _k, 'not reached',
                REACHED),
          timed(runs, lambda r: runs_lib.hours_to(r, 'train/return', 900), '{:.2f} h'.format,
                 'not reached', REACHED),
          _cell([runs_lib.params(r) for r in runs], '{:,.0f}'.format)]


def paper_table(entries) -> str:
  """The paper's Table 1 row of each model beside our entries of its config ('not run' where
  there are none)."""
  head = ['model (ours)', 'paper: final score at 1.1M', 'ours: training-episode return',
          'paper: FPS(Pol.)', 'ours', 'paper: FPS(Trn.)', 'ours', 'paper: steps to 900',
          'ours: frames to 900', 'paper: hours to 900', 'ours: training hours to 900',
          'paper: parameters', 'ours']
  rows = []
  for config, p in PAPER.items():
    for e in [e for e in entries if e.config == config] or [None]:
      o = ['not run'] * 6 if e is None else _ours(e)
      rows.append([f'{p.model} ({config if e is None else e.label})', p.score, o[0],
                   p.fps_policy, o[1], p.fps_train, o[2], p.steps_to_900, o[3], p.hours_to_900,
                   o[4], p.params, o[5]])
  return _markdown(head, rows)


WALKER_TEXT = """\
The official DreamerV3 score file holds training-episode returns (sampled actions) as means over
the episodes ending within +-10k env frames of each point. Ours are read the same way: every
return below is the mean of the lines logged within +-10k env frames of the mark (a line of
`train/return` is the mean of the training episodes that ended since the line before; all
environments' episodes end together, so each line holds as many), and "frames to" is the first
10k-frame window centre whose mean reaches the level. So our training episodes (`train/return`)
are the like-for-like comparison; eval (`eval/return`: sampled actions of one fixed policy on
separate environments) is shown beside them, labelled. sd is over seeds (population, as the official ten's). A run that stopped before 250k
frames is kept: its last env frame is marked."""

PAPER_TEXT = f"""\
The paper's final scores are after {PAPER_FRAMES / 1e6:.1f}M env steps and its speeds on an
NVIDIA A800; ours stop at {_k(OUR_FRAMES)} env frames, so its final score and our return at
{_k(OUR_FRAMES)} (or the last mark a run reached) are different budgets, not the same measure.
Its steps and hours to 900 are read from its text (Sec. 4.3); ours are the frames (and the
training hours at them) where the training-episode return's window mean first reaches 900. Our
FPS(Pol.) is env frames per second of training and FPS(Trn.) replayed steps per second
(README). A config's speeds are pooled over its seeds only on one card; where its seeds ran
on different cards, each card's are given apart."""


def _walker_tables(walker, reference, outcomes) -> list:
  if not walker:
    return ['## walker_walk', 'No walker_walk run here.']
  return ['## walker_walk: return at env frames', WALKER_TEXT,
          measure_table(walker, WALKER_KEYS, MARKS, LEVELS, '{:.1f}'.format, '{:g}'.format,
                        official=reference),
          '## walker_walk: speed and size', speed_table(walker, outcomes),
          "## The paper's Table 1 beside ours", PAPER_TEXT, paper_table(walker)]


def _metaworld_tables(mw, outcomes) -> list:
  if not mw:
    return ['## MetaWorld Reach', 'No MetaWorld Reach run here.']
  return ['## MetaWorld Reach: success rate at env frames',
          'Success: the fraction of episodes that succeeded, as a +-10k-frame window mean '
          '(there is no official reference).',
          measure_table(mw, MW_SUCCESS, MW_MARKS, (MW_LEVEL,), '{:.0%}'.format, '{:.0%}'.format),
          '## MetaWorld Reach: speed and size', speed_table(mw, outcomes)]


def tables(entries, reference, outcomes) -> str:
  """The markdown sections of the tables: walker_walk (returns, speed, the paper's Table 1)
  and MetaWorld Reach, or a line saying there is no run of one."""
  walker, mw = _by_task(entries)
  return '\n\n'.join(_walker_tables(walker, reference, outcomes) + _metaworld_tables(mw, outcomes))


# --- RESULTS.md ------------------------------------------------------------------------------

def kept_reading(path: str) -> str:
  """The reading section of the file at `path`, from its first marker to its second, verbatim;
  an empty section where the file does not exist. A file without exactly one pair of markers is
  refused, so that no hand-written text is overwritten."""
  start, end = READING
  if not os.path.exists(path):
    return f'{start}\n{end}'
  with open(path) as f:
    text = f.read()
  if text.count(start) != 1 or text.count(end) != 1 or text.index(start) > text.index(end):
    raise ValueError(f'{path}: needs one {start} ... {end} section for report.py to keep; '
                     'not overwritten')
  return text[text.index(start):text.index(end) + len(end)]


def results(command, entries, body, sections, figure_dir, reading, lacking=()) -> str:
  """RESULTS.md: how it was made, the tables, the figures (linked from `figure_dir`, relative
  to the file), the KAN runs `lacking` their kan_functions.jsonl (runs_lib.Run) and the kept
  reading section."""
  roots = sorted({r.root for e in entries for r in e.runs})
  figures = []
  for section, names in sections.items():
    figures.append(f'### {section}')
    figures += [f'![{section}: {n}]({figure_dir}/{n})' for n in names]
  if 'KAN edge functions' not in sections:
    figures += ['### KAN edge functions', 'No run here has a kan_functions.jsonl.']
  if lacking:
    figures.append('Runs with KAN or FastKAN predictors or actor but no kan_functions.jsonl: '
                   + '; '.join(f'{r.label} ({", ".join(runs_lib.probed_modules(r))})'
                               for r in lacking) + '.')
  return '\n\n'.join([
      '# Results', f'Written by `{command}` from the runs under {", ".join(roots)}; '
      'everything but the reading section is rewritten each time.', body, '## Figures',
      '\n\n'.join(figures), '## Reading against the paper',
      'Written by hand between the two markers; report.py keeps that text as it is.',
      reading]) + '\n'


def _rank(entry):
  """Entries in the paper's order of models, then the other configs by name."""
  order = list(PAPER)
  return (order.index(entry.config) if entry.config in order else len(order), entry.config,
          entry.label)


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('logdirs', nargs='+')
  p.add_argument('--out', default='report', help='folder of the figures and table.md')
  p.add_argument('--results', metavar='FILE', help='also write FILE (e.g. docs/RESULTS.md)')
  p.add_argument('--no-reference', dest='reference', action='store_false',
                 help="leave out the official DreamerV3 walker_walk curve and rows")
  args = p.parse_args(argv)
  try:
    runs = runs_lib.find_runs(args.logdirs)
    kan = [(r, k) for r in runs if (k := runs_lib.read_kan_functions(r)) is not None]
    reading = kept_reading(args.results) if args.results else None
    outcomes = runs_lib.sweep_outcomes(args.logdirs)
  except (FileNotFoundError, ValueError) as e:
    print(f'report.py: {e}', file=sys.stderr)
    return 2
  try:
    import matplotlib
  except ImportError:
    print("report.py: matplotlib is not installed: pip install -e '.[plot]'", file=sys.stderr)
    return 2
  matplotlib.use('Agg')
  entries = sorted(runs_lib.entries(runs), key=_rank)
  os.makedirs(args.out, exist_ok=True)
  sections, written = write_figures(entries, kan, args.out, args.reference)
  body = tables(entries, args.reference, outcomes)
  print(body)
  if args.results:             # the tables go into FILE, not a second copy beside the figures
    figure_dir = os.path.relpath(args.out, os.path.dirname(os.path.abspath(args.results)))
    drawn = {id(r) for r, _ in kan}
    lacking = [r for e in entries for r in e.runs
               if runs_lib.probed_modules(r) and id(r) not in drawn]
    text = results('python report.py ' + ' '.join(argv), entries, body, sections, figure_dir,
                   reading, lacking)
    path = args.results
  else:
    text, path = body + '\n', os.path.join(args.out, 'table.md')
  with open(path, 'w') as f:
    f.write(text)
  print(f'\nwrote {", ".join([os.path.join(args.out, n) for n in written] + [path])}')
  return 0

