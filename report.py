"""Figures and the summary table of one or more training runs (the paper's Table 1, Figs. 1-4).

  python report.py runs/baseline-seed0 runs/fkan_pred-seed0 --out docs/figures
  python report.py runs/ --threshold 900 --smoothing 0.8

Each argument is a run folder (with metrics.jsonl) or a folder of runs. Writes into --out:
return_vs_frames.png (with the official DreamerV3 curve unless --no-reference; our runs' bold
line is then the same centred +-10k-frame window mean as the official one),
return_vs_hours.png (time in training calls, evaluation excluded; in minutes for runs under 2 h),
losses.png (image, reward, continue, policy and value losses) and table.md; prints the table.
Curves: the raw trace faint, its debiased exponential moving average (--smoothing) bold; runs
of one config share a colour. Needs matplotlib (`pip install -e '.[plot]'`).
"""

from __future__ import annotations

import argparse
import os
import sys

LOSSES = ('loss/image', 'loss/reward', 'loss/continue', 'loss/policy', 'loss/value')
LOSS_UNITS = {'loss/image': 'squared error, summed over pixels', 'loss/reward': 'NLL (nats)',
              'loss/continue': 'NLL (nats)', 'loss/policy': 'REINFORCE loss',
              'loss/value': 'NLL (nats)'}


def _colours(runs):
  import matplotlib.pyplot as plt
  cycle = plt.rcParams['axes.prop_cycle'].by_key()['color']
  names = list(dict.fromkeys(r.config for r in runs))
  return {n: cycle[i % len(cycle)] for i, n in enumerate(names)}


def _curves(ax, runs, key_of, x_index, smoothing, colours, x_scale=1.0, window=False):
  """Each run's raw trace faint and its smoothed trace bold: the debiased EMA, or with `window`
  the centred +-10k-frame mean the official reference uses."""
  from mjx_kandreamer import runs as runs_lib
  labelled = set()
  for run in runs:
    data = runs_lib.series(run, key_of(run))
    x, y = data[x_index] * x_scale, data[2]
    if not len(y):
      continue
    c = colours[run.config]
    marker = 'o' if len(y) <= 30 else None        # a short run's points stay visible
    ax.plot(x, y, color=c, alpha=0.25, linewidth=0.8, marker=marker, markersize=3)
    bold = runs_lib.centred_mean(data[0], y) if window else runs_lib.smooth(y, smoothing)
    ax.plot(x, bold, color=c, linewidth=1.8, marker=marker,
            markersize=4, label=None if run.config in labelled else run.config)
    labelled.add(run.config)
  if labelled:
    ax.legend(fontsize=8)
  ax.grid(alpha=0.3)


def _reference(ax, runs):
  """The official DreamerV3's ten seeds up to 50k frames beyond the longest run: their mean with
  a +-1 sd band, and the lowest and highest seed at each point."""
  from mjx_kandreamer import runs as runs_lib
  ref = runs_lib.official()
  last = max(runs_lib.last_point(r)[0] for r in runs)
  keep = ref.frames <= last + ref.frames[0]
  if not keep.any():
    return
  x = ref.frames[keep]
  ax.fill_between(x, (ref.mean - ref.sd)[keep], (ref.mean + ref.sd)[keep], color='black',
                  alpha=0.12, linewidth=0, label='DreamerV3 official: 10-seed mean +- sd')
  ax.plot(x, ref.mean[keep], color='black', linewidth=1.2)
  ax.plot(x, ref.low[keep], color='black', linestyle=':', linewidth=0.9,
          label='DreamerV3 official: lowest / highest seed')
  ax.plot(x, ref.high[keep], color='black', linestyle=':', linewidth=0.9)
  ax.legend(fontsize=8)


def return_figure(runs, by_time: bool, smoothing: float, colours, reference: bool):
  """(figure, axes) of the return against env frames (with the official reference, clipped
  to our runs) or against training time (minutes for runs under two hours)."""
  import matplotlib.pyplot as plt
  from mjx_kandreamer import runs as runs_lib
  fig, ax = plt.subplots(figsize=(6, 4))
  minutes = max(runs_lib.last_point(r)[1] for r in runs) < 2.0
  scale = (60.0 if minutes else 1.0) if by_time else 1.0
  window = reference and not by_time       # smoothed as the reference is, so they compare
  _curves(ax, runs, runs_lib.return_key, 1 if by_time else 0, smoothing, colours, scale, window)
  if not by_time and reference:
    _reference(ax, runs)
    # The axis spans our runs; the reference is clipped to them, never the other way round.
    ax.set_xlim(0, 1.05 * max(runs_lib.last_point(r)[0] for r in runs))
  ax.set_xlabel(('minutes (training)' if minutes else 'hours (training)') if by_time
                else 'env frames')
  ax.set_ylabel('episode return (eval where logged)')
  ax.set_title('walker_walk')
  fig.tight_layout()
  return fig, ax


def _fmt(v, f):
  return '-' if v is None else format(v, f)


def _weight(text: str) -> float:
  value = float(text)
  if not 0.0 <= value < 1.0:
    raise argparse.ArgumentTypeError(f'{value} must be in [0, 1)')
  return value


def table(summaries, outcomes=None) -> str:
  """One row per run; `outcomes` (a list beside summaries) adds sweep.py's outcome column."""
  head = ('| run | final score | at env frames | frames to threshold | hours to threshold | '
          'FPS(Pol.) | FPS(Trn.) | parameters |')
  cols = 8
  if outcomes is not None:
    head, cols = head + ' outcome |', 9
  lines = [head, '| --- ' * cols + '|']
  for i, s in enumerate(summaries):
    line = (f'| {s["run"]} | {_fmt(s["final_score"], ".1f")} | {_fmt(s["final_frames"], ",")} | '
            f'{_fmt(s["frames_to_threshold"], ",")} | {_fmt(s["hours_to_threshold"], ".2f")} | '
            f'{_fmt(s["fps_policy"], ".1f")} | {_fmt(s["fps_train"], ",.0f")} | '
            f'{_fmt(s["params"], ",")} |')
    if outcomes is not None:
      line += f' {outcomes[i] or "-"} |'
    lines.append(line)
  return '\n'.join(lines)


def config_table(groups) -> str:
  """Table 1's form: one row per config, mean +- std over its seeds."""
  lines = ['| config | seeds | final score (mean +- std) | seeds reaching threshold | '
           'frames to threshold (mean) | hours to threshold (mean) | FPS(Pol.) | FPS(Trn.) | '
           'parameters |', '| --- ' * 9 + '|']
  for g in groups:
    score = ('-' if g['final_mean'] is None else f'{g["final_mean"]:.1f}' if g['finals'] < 2
             else f'{g["final_mean"]:.1f} +- {g["final_std"]:.1f}')
    lines.append(f'| {g["config"]} | {g["seeds"]} | {score} | {g["reached"]}/{g["seeds"]} | '
                 f'{_fmt(g["frames_to_threshold"], ",.0f")} | {_fmt(g["hours_to_threshold"], ".2f")} | '
                 f'{_fmt(g["fps_policy"], ".1f")} | {_fmt(g["fps_train"], ",.0f")} | '
                 f'{_fmt(g["params"], ",")} |')
  return '\n'.join(lines)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('logdirs', nargs='+')
  p.add_argument('--out', default='report')
  p.add_argument('--smoothing', type=_weight, default=0.8, help='EMA weight in [0, 1)')
  p.add_argument('--threshold', type=float, default=900.0, help='return for "frames/hours to"')
  p.add_argument('--no-reference', dest='reference', action='store_false',
                 help="leave out the official DreamerV3 walker_walk curve")
  args = p.parse_args(argv)
  from mjx_kandreamer import runs as runs_lib
  try:
    runs = runs_lib.find_runs(args.logdirs)
  except (FileNotFoundError, ValueError) as e:
    print(f'report.py: {e}', file=sys.stderr)
    return 2
  try:
    import matplotlib
  except ImportError:
    print("report.py: matplotlib is not installed: pip install -e '.[plot]'", file=sys.stderr)
    return 2
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt
  os.makedirs(args.out, exist_ok=True)
  colours = _colours(runs)
  for by_time, name in ((False, 'return_vs_frames'), (True, 'return_vs_hours')):
    fig, _ = return_figure(runs, by_time, args.smoothing, colours, args.reference)
    fig.savefig(os.path.join(args.out, f'{name}.png'), dpi=120)
    plt.close(fig)
  fig, axes = plt.subplots(1, len(LOSSES), figsize=(4 * len(LOSSES), 3.2))
  for ax, key in zip(axes, LOSSES):
    _curves(ax, runs, lambda run, key=key: key, 0, args.smoothing, colours)
    ax.set_title(key.split('/')[1])
    ax.set_xlabel('env frames')
    ax.set_ylabel(LOSS_UNITS[key])
  fig.tight_layout()
  fig.savefig(os.path.join(args.out, 'losses.png'), dpi=110)
  plt.close(fig)
  summaries = [runs_lib.summary(r, args.threshold) for r in runs]
  swept = runs_lib.sweep_outcomes(args.logdirs)
  outcomes = None
  if swept:                       # a --seeds program's seedN folders share their parent's entry
    outcomes = [swept.get(os.path.abspath(r.path)) or swept.get(os.path.abspath(
        os.path.dirname(r.path))) for r in runs]
  text = (config_table(runs_lib.by_config(zip(runs, summaries))) + '\n\n' +
          table(summaries, outcomes))
  reference = runs_lib.reference_table(runs) if args.reference else ''
  if reference:
    text += '\n\n' + reference
  with open(os.path.join(args.out, 'table.md'), 'w') as f:
    f.write(f'Return threshold {args.threshold:g}; hours count training calls only.\n\n{text}\n')
  print(text)
  print(f'\nwrote {args.out}/return_vs_frames.png, return_vs_hours.png, losses.png, table.md')
  return 0


if __name__ == '__main__':
  sys.exit(main())
