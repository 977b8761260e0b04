"""Train KAN-Dreamer on DMC walker_walk from pixels.

  python train.py                                  # the paper's baseline
  python train.py --config fkan_pred --seed 1      # a variant (configs/*.toml)
  python train.py --config smoke --set train.batch_size=8 --logdir runs/smoke
  python train.py --config kan_ac --dry-run        # build, print parameter counts, exit

--dry-run ends with one JSON line {"config": NAME, "total": N, "modules": {...}}.
"""

from __future__ import annotations

import argparse
import json
import sys


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--config', default='baseline', help='configs/NAME.toml or a path to a .toml')
  p.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                 help='dotted override, e.g. train.batch_size=32 (repeatable)')
  p.add_argument('--dry-run', action='store_true', help='build the agent, print parameter counts')
  return p.parse_args(argv)


def dry_run(cfg) -> dict:
  import jax
  import envs
  from mjx_kandreamer.agent import Agent
  env = envs.make(cfg.env.task, action_repeat=cfg.env.action_repeat,
                  image_size=cfg.env.image_size, camera=cfg.env.camera)
  agent = Agent(cfg, env.action_size)
  counts = agent.param_counts(jax.eval_shape(agent.init_params, jax.random.PRNGKey(0)))
  total = sum(counts.values())
  width = max(len(k) for k in counts)
  print(f'{cfg.name}: {cfg.description}')
  for name, n in counts.items():
    print(f'  {name:<{width}}  {n:>12,}')
  print(f'  {"total":<{width}}  {total:>12,}  (trainable; the slow critic copy is not counted)')
  line = {'config': cfg.name, 'total': total, 'modules': counts}
  print(json.dumps(line))
  return line


def main(argv=None):
  args = parse_args(argv)
  from mjx_kandreamer import config
  try:
    cfg = config.load(args.config, args.overrides)
  except config.ConfigError as e:
    print(f'train.py: config error: {e}', file=sys.stderr)
    return 2
  if args.dry_run:
    dry_run(cfg)
    return 0
  print('train.py: training is not implemented yet (issue 5); use --dry-run', file=sys.stderr)
  return 1


if __name__ == '__main__':
  sys.exit(main())
