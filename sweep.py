"""Run a list of variants x seeds, one train.py program after another; resumable.

  python sweep.py --configs baseline kan_vis fkan_vis kan_pred fkan_pred kan_ac fkan_ac \\
      --seeds 0 1 2 --steps 300000 --root runs/ablation
  python sweep.py ... --together        # one program per config, its seeds vmapped (--seeds K)
  python sweep.py ... --dry-run         # print the plan only
  python report.py runs/ablation --out docs/figures

Each run gets ROOT/CONFIG-seedS (with --together ROOT/CONFIG-seedsS0-K). The sweep looks at
each logdir first. A finished run (metrics.jsonl reached --steps) is skipped. A run with
checkpoints is resumed. Anything else starts fresh. A run that fails does not stop the
sweep. Its outcome (finished, diverged: non-finite loss, interrupted, failed) goes to
ROOT/sweep.jsonl with the command, exit code and wall time, so a report can name the runs
that diverged or were cut short.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
OUTCOMES = {0: 'finished', 3: 'diverged (non-finite loss)', 130: 'interrupted', 143: 'interrupted'}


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


def plan(configs, seeds, steps: int, root: str, together: bool = False) -> list[dict]:
  """One entry per program: config, seeds, logdir, action (skip | resume | start), args."""
  if together and sorted(seeds) != list(range(min(seeds), min(seeds) + len(seeds))):
    raise ValueError(f'--together needs consecutive seeds, got {seeds}')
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


def main(argv=None, runner=subprocess.call) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--configs', nargs='+', required=True)
  p.add_argument('--seeds', nargs='+', type=int, default=[0])
  p.add_argument('--steps', type=int, required=True, help='env frames per run')
  p.add_argument('--root', default='runs/sweep')
  p.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE')
  p.add_argument('--together', action='store_true', help="one program per config (train.py --seeds)")
  p.add_argument('--dry-run', action='store_true')
  args = p.parse_args(argv)
  from mjx_kandreamer import config
  try:                                       # every config and override checked before any run
    for name in args.configs:
      config.load(name, args.overrides)
    entries = plan(args.configs, args.seeds, args.steps, args.root, args.together)
  except (config.ConfigError, ValueError) as e:
    print(f'sweep.py: {e}', file=sys.stderr)
    return 2
  for e in entries:
    print(f'{e["action"]:>6}  {e["logdir"]}')
  if args.dry_run:
    return 0
  os.makedirs(args.root, exist_ok=True)
  failed = 0
  for e in entries:
    if e['action'] == 'skip':
      continue
    cmd = [sys.executable, os.path.join(HERE, 'train.py'), *e['args']]
    cmd += sum((['--set', o] for o in args.overrides), [])
    print(f'\n$ {" ".join(cmd)}', flush=True)
    t0 = time.time()
    code = runner(cmd)
    outcome = OUTCOMES.get(code, f'failed (exit code {code})')
    failed += code != 0
    with open(os.path.join(args.root, 'sweep.jsonl'), 'a') as f:
      f.write(json.dumps(dict(config=e['config'], seeds=e['seeds'], logdir=e['logdir'],
                              action=e['action'], command=cmd, exit_code=code, outcome=outcome,
                              wall_s=round(time.time() - t0, 1),
                              frames=_last_frames(e['logdir']))) + '\n')
    print(f'sweep.py: {e["logdir"]}: {outcome}', flush=True)
    if code in (130, 143):                   # the user stopped it: stop the sweep too
      break
  return 1 if failed else 0


if __name__ == '__main__':
  sys.exit(main())
