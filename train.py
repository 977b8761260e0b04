"""Train KAN-Dreamer on DMC walker_walk from pixels.

  python train.py                                  # the paper's baseline
  python train.py --config fkan_pred --seed 1      # a variant (configs/*.toml)
  python train.py --config smoke --set train.batch_size=8 --logdir runs/smoke
  python train.py --logdir runs/smoke --resume     # continue a run with its own config
  python train.py --config kan_ac --dry-run        # build, print parameter counts, exit
  python train.py --config kan_ac --minutes 110    # within a 2-hour job: stop cleanly, resume later

--dry-run ends with one JSON line {"config": NAME, "total": N, "modules": {...}}.
Exit status: 0 trained (or the run was already complete), 2 a bad argument, config or logdir
(one line names it; nothing is changed), 3 a non-finite loss or gradient, 4 stopped at the
--minutes budget (evaluated and checkpointed; --resume continues it), 130 / 143 stopped by
SIGINT / SIGTERM. A first signal stops the run after the jitted call in flight and saves a
checkpoint; a second one quits at once, keeping the last checkpoint.
"""

from __future__ import annotations

import argparse
import sys


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--config', default=None,
                 help='configs/NAME.toml or a path to a .toml (default: baseline; with --resume '
                      "the run's own config.json)")
  p.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                 help='dotted override, e.g. train.batch_size=32 (repeatable)')
  p.add_argument('--logdir', default=None, help='default: runs/CONFIG-seedSEED')
  p.add_argument('--steps', type=int, default=None, help='env frames (overrides run.steps)')
  p.add_argument('--seed', type=int, default=None, help='overrides run.seed')
  p.add_argument('--resume', action='store_true',
                 help='continue the run in --logdir (default: the one --config and --seed name)')
  p.add_argument('--seeds', type=int, default=None, metavar='K',
                 help='train K independent agents (seeds run.seed .. run.seed + K - 1) in one '
                      'program; each logs to LOGDIR/seedN')
  p.add_argument('--compile-cache', default=None, metavar='DIR',
                 help="JAX's persistent compilation cache, shared by the runs of a machine "
                      '(default: $JAX_COMPILATION_CACHE_DIR, else ~/.cache/mjx-kandreamer/xla; '
                      '"none": off)')
  p.add_argument('--allow-cpu', action='store_true',
                 help='train on a CPU-only machine even when the estimate runs to hours')
  p.add_argument('--minutes', type=float, default=None, metavar='M',
                 help='stop within about M minutes of the start (a job\'s time limit): the last '
                      'line that fits evaluates and checkpoints; exit 4, --resume continues it')
  p.add_argument('--dry-run', action='store_true', help='build the agent, print parameter counts')
  return p.parse_args(argv)


def main(argv=None, stop=None) -> int:
  args = parse_args(argv)
  from mjx_kandreamer import stopping
  stop = stop or stopping.Stop()          # before the imports: a signal in them is heard too
  import envs  # noqa: F401  (first: it sets XLA's CPU flag before JAX starts a backend)
  from mjx_kandreamer import trainer     # after parsing: --help needs no JAX
  return trainer.main(args.config, args.overrides, args.logdir, args.steps, args.seed,
                      args.resume, args.seeds, args.compile_cache, args.allow_cpu, args.dry_run,
                      stop, args.minutes)


if __name__ == '__main__':
  from mjx_kandreamer import stopping
  stop = stopping.Stop()
  stopping.exit_process(main(stop=stop), stop)
