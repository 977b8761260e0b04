"""Run a list of variants x seeds, one train.py program after another; resumable.

  python sweep.py --configs baseline kan_vis fkan_vis kan_pred fkan_pred kan_ac fkan_ac \\
      --seeds 0 1 2 --steps 300000 --root runs/ablation
  python sweep.py ... --separate        # one program per seed, not per config
  python sweep.py ... --dry-run         # print the plan only
  python sweep.py ... --dry-run --minutes 26   # and the frames each run reaches in 26 minutes
  python report.py runs/ablation --out docs/figures

A config's seeds train in one program by default (train.py --seeds K, the K agents vmapped:
more env frames per GPU-second than one run alone or K processes side by side, BENCHMARKS.md);
with --separate each seed is its own run, as where a machine's time bounds one program. Each
program gets ROOT/CONFIG-seedsS0-K (ROOT/CONFIG-seedS for one seed). The sweep looks at
each logdir first. A finished run (metrics.jsonl reached --steps) is skipped. A run with
checkpoints is resumed. Anything else starts fresh. A run that fails does not stop the
sweep. Its outcome (finished, diverged: non-finite loss, stopped at its time budget,
interrupted, failed) goes to ROOT/sweep.jsonl with the command, exit code and wall time, so a
report can name the runs that diverged or were cut short. A Ctrl-C (or SIGTERM, or the
terminal closing) stops the run in progress as it stops train.py (after the call in flight,
with a checkpoint; a second one at once), then the sweep, which a rerun of the same command
resumes.

With --minutes, the plan also gives each run's expected minutes and the env frames it reaches
within the sweep's budget, one run after another: each config's measured speed is, over its
runs under --fps-from (where a config has none yet, its task's baseline's, marked: baseline
for walker_walk, mw_reach_baseline for MetaWorld Reach), the median of the env frames per
elapsed second after the first line (evaluations and checkpoints included), or where the lines
lack perf/elapsed_s the median FPS(Pol.) of the training calls, plus
--startup-min per run for building and compiling.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # the checkout: train.py, docs/
OUTCOMES = {0: 'finished', 3: 'diverged (non-finite loss)', 4: 'stopped at its time budget',
            130: 'interrupted', 143: 'interrupted'}


def _last_frames(logdir: str) -> int:
  """The env frames of the last complete metrics line under logdir (0 if none)."""
  last = 0
  for root, _, files in os.walk(logdir):
    if 'metrics.jsonl' in files:
      with open(os.path.join(root, 'metrics.jsonl')) as f:
        for line in f:
          try:
            last = max(last, int(json.loads(line)['env_frames']))
          except (ValueError, KeyError):
            pass
  return last


def plan(configs, seeds, steps: int, root: str, together: bool = True) -> list[dict]:
  """One entry per program: config, seeds, logdir, action (skip | resume | start), args."""
  together = together and len(seeds) > 1
  if together and sorted(seeds) != list(range(min(seeds), min(seeds) + len(seeds))):
    raise ValueError(f'seeds in one program must be consecutive, got {seeds} (or --separate)')
  groups = [(c, list(seeds)) for c in configs] if together else \
      [(c, [s]) for c in configs for s in seeds]
  entries = []
  for config, group in groups:
    name = (f'{config}-seeds{group[0]}-{len(group)}' if together else f'{config}-seed{group[0]}')
    logdir = os.path.join(root, name)
    ckpts = os.path.join(logdir, 'checkpoints')
    if os.path.isdir(logdir) and _last_frames(logdir) >= steps:
      action = 'skip'
    elif os.path.isdir(ckpts) and os.listdir(ckpts):
      action = 'resume'
    else:
      action = 'start'
    args = ['--config', config, '--seed', str(group[0]), '--steps', str(steps), '--logdir', logdir]
    if together:
      args += ['--seeds', str(len(group))]
    if action == 'resume':
      args.append('--resume')
    entries.append(dict(config=config, seeds=group, logdir=logdir, action=action, args=args))
  return entries


def measured_fps(root: str) -> dict:
  """{config: (env frames/s, card or None, whether the rate counts the run's elapsed time)}
  over the runs under `root` (none: {}) on one card (`_one_card`): the median over runs of
  `_elapsed_rate` (evaluations and checkpoints included) where the lines log perf/elapsed_s,
  else the median FPS(Pol.) of the training calls."""
  import numpy as np
  from mjx_kandreamer import runs as runs_lib
  try:
    found = runs_lib.find_runs([root])
  except FileNotFoundError:
    return {}
  out = {}
  for config in sorted({r.config for r in found}):
    mine, card = _one_card([r for r in found if r.config == config])
    rates = [r for r in map(_elapsed_rate, mine) if r is not None]
    if rates:
      out[config] = (float(np.median(rates)), card, True)
      continue
    fps = np.concatenate([runs_lib.series(r, 'perf/fps_policy')[2][1:] for r in mine])
    if len(fps):
      out[config] = (float(np.median(fps)), card, False)
  return out


def _one_card(runs):
  """(the runs on the card most of them recorded, that card), so that two cards' rates never
  pool; a tie goes to a card with a run that logs perf/elapsed_s (its rate counts evaluations
  and checkpoints), then to the card named first, and runs that record no card (None) count
  only where none records one."""
  from mjx_kandreamer import runs as runs_lib
  cards = [runs_lib.card(r) for r in runs]
  timed = {c for r, c in zip(runs, cards) if _elapsed_rate(r) is not None}
  card = max(dict.fromkeys(cards), key=lambda c: (c is not None, cards.count(c), c in timed))
  return [r for r, c in zip(runs, cards) if c == card], card


def _elapsed_rate(run):
  """Env frames per elapsed second between a run's consecutive lines (a resumed process's
  clock restarts, so a pair across a restart is left out); None without perf/elapsed_s."""
  import numpy as np
  from mjx_kandreamer import runs as runs_lib
  frames, _, elapsed = runs_lib.series(run, 'perf/elapsed_s')
  df, de = np.diff(frames), np.diff(elapsed)
  keep = de > 0
  return float(df[keep].sum() / de[keep].sum()) if keep.any() else None


def task_baselines(cfgs: dict) -> dict:
  """{name: the config of configs/ that trains the baseline's model on that config's task
  (env.task), or None} for loaded configs {name: Config}: whose measured rate a config
  without one borrows (a variant's env costs what its task's baseline's does; its model may
  cost more or less)."""
  from mjx_kandreamer import config
  model = config.load('baseline').model
  by_task = {}
  for name in config.available():            # sorted: 'baseline' before any other of its task
    cfg = config.load(name)
    if cfg.model == model:
      by_task.setdefault(cfg.env.task, name)
  return {n: by_task.get(cfg.env.task) for n, cfg in cfgs.items()}


def estimate(entries, steps: int, minutes: float, fps: dict, startup_min: float,
             baselines: dict) -> list[str]:
  """One line per entry: the minutes it needs and the frames it reaches within `minutes`
  when the entries run one after another. A config with no measured rate takes its task's
  baseline's (`baselines`: task_baselines')."""
  left, lines = minutes, []
  for e in entries:
    done = _last_frames(e['logdir']) if e['action'] == 'resume' else 0
    if e['action'] == 'skip':
      lines.append(f'{e["logdir"]}: finished')
      continue
    borrowed = baselines[e['config']]
    rate, card, elapsed = fps.get(e['config']) or fps.get(borrowed) or (None, None, False)
    if rate is None:
      lines.append(f'{e["logdir"]}: no measured FPS under --fps-from')
      continue
    # K vmapped seeds share one run's rate: a lower bound, since packing raises the total.
    rate *= 1 / len(e['seeds'])
    guess = '' if e['config'] in fps else f' ({borrowed}\'s FPS: none measured for it)'
    if len(e['seeds']) > 1:
      guess += f' per seed (one run\'s / {len(e["seeds"])}: at least)'
    need = startup_min + (steps - done) / rate / 60
    reach = min(steps, done + max(0.0, left - startup_min) * 60 * rate)
    left -= min(left, need)
    unit = 'env frames/s of elapsed time' if elapsed else 'FPS(Pol.)'
    lines.append(f'{e["logdir"]}: {rate:.0f} {unit}{guess} on {card or "a card not recorded"}: '
                 f'{need:.1f} min to {steps:,} frames; reaches {reach:,.0f} frames'
                 + (' (short)' if reach < steps else '')
                 + ('' if elapsed else ' (training calls only: evaluations and checkpoints '
                    'add to it)'))
  return lines


def call_train(cmd) -> int:
  """Runs one train.py command to its end; its exit status. The run has its own session, so a
  Ctrl-C at the terminal (a SIGINT to the foreground group) reaches the sweep only, which
  passes each SIGINT / SIGTERM on to the run once, and a SIGHUP (the terminal closed) as a
  SIGTERM: the run then stops after its call in flight with a checkpoint (a second signal
  quits it at once), and the sweep waits for it instead of killing it."""
  proc = subprocess.Popen(cmd, start_new_session=True)
  passed_as = {signal.SIGINT: signal.SIGINT, signal.SIGTERM: signal.SIGTERM,
               signal.SIGHUP: signal.SIGTERM}
  old = {s: signal.signal(s, lambda signum, _: proc.send_signal(passed_as[signum]))
         for s in passed_as}
  try:
    return proc.wait()
  finally:
    for s, handler in old.items():
      signal.signal(s, handler)


def main(argv=None, runner=call_train) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--configs', nargs='+', required=True)
  p.add_argument('--seeds', nargs='+', type=int, default=[0])
  p.add_argument('--steps', type=int, required=True, help='env frames per run')
  p.add_argument('--root', default='runs/sweep')
  p.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE')
  p.add_argument('--separate', action='store_true',
                 help="one program per seed (default: one per config, train.py --seeds K)")
  p.add_argument('--dry-run', action='store_true')
  p.add_argument('--minutes', type=float, default=None,
                 help="the sweep's budget in minutes: print each run's expected frames")
  p.add_argument('--fps-from', default=os.path.join(ROOT, 'docs', 'runs'),
                 help='logdirs whose median FPS(Pol.) per config the estimate uses')
  p.add_argument('--startup-min', type=float, default=2.5,
                 help='minutes per run before its first metric line (build and compile)')
  args = p.parse_args(argv)
  from mjx_kandreamer import config
  try:                                       # every config and override checked before any run
    cfgs = {name: config.load(name, args.overrides) for name in args.configs}
    entries = plan(args.configs, args.seeds, args.steps, args.root, not args.separate)
  except (config.ConfigError, ValueError) as e:
    print(f'sweep.py: {e}', file=sys.stderr)
    return 2
  for e in entries:
    print(f'{e["action"]:>6}  {e["logdir"]}')
  if args.minutes is not None:
    for line in estimate(entries, args.steps, args.minutes, measured_fps(args.fps_from),
                         args.startup_min, task_baselines(cfgs)):
      print(f'  {line}')
  if args.dry_run:
    return 0
  os.makedirs(args.root, exist_ok=True)
  codes = []
  for e in entries:
    if e['action'] != 'skip':
      codes.append(_run(e, args, runner))
      if codes[-1] in (130, 143):          # the user stopped it: stop the sweep too
        break
  return 1 if any(c != 0 for c in codes) else 0


def _run(e, args, runner) -> int:
  """Runs one entry's train.py and records its outcome in ROOT/sweep.jsonl."""
  cmd = [sys.executable, os.path.join(ROOT, 'train.py'), *e['args']]
  cmd += sum((['--set', o] for o in args.overrides), [])
  print(f'\n$ {" ".join(cmd)}', flush=True)
  t0 = time.time()
  code = runner(cmd)
  outcome = OUTCOMES.get(code, f'failed (exit code {code})')
  with open(os.path.join(args.root, 'sweep.jsonl'), 'a') as f:
    f.write(json.dumps(dict(config=e['config'], seeds=e['seeds'], logdir=e['logdir'],
                            action=e['action'], command=cmd, exit_code=code, outcome=outcome,
                            wall_s=round(time.time() - t0, 1),
                            frames=_last_frames(e['logdir']))) + '\n')
  print(f'sweep.py: {e["logdir"]}: {outcome}', flush=True)
  return code

