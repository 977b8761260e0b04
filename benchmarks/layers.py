"""Forward + backward time of one head (backbone + output layer) of each config, at its sizes.

python benchmarks/layers.py --out bench_layers.jsonl
python benchmarks/layers.py --groups ac --rows 16384 --repeats 50

Each head is the agent's own (Agent(cfg).heads: the module's kind, width, depth, its kind's
[model.KIND] options and the compute dtype, as a run of the config builds it): the `pred` group
times the reward head of baseline, fkan_pred and kan_pred, the `ac` group the actor head of
baseline, fkan_ac and kan_ac. The input is the feature (deter + stoch x classes, 2560 at the
paper's sizes); rows 1024 are a replayed batch (16 x 64), 16384 the imagination's (1024 x 16).
The time is one jitted value-and-grad with respect to the parameters and the input (the
reward head's input gradient reaches the world model), warm, synchronised, median of repeats.
"""

import argparse
import datetime
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.common import action_size, commit, device_name, time_fn, write_jsonl

GROUPS = {'pred': ('reward', ('baseline', 'fkan_pred', 'kan_pred')),
          'ac': ('actor', ('baseline', 'fkan_ac', 'kan_ac'))}


def build_head(config_name: str, module: str, overrides=()):
  """(the agent's head `module` for config `config_name`, its input width)."""
  from mjx_kandreamer import config
  from mjx_kandreamer.agent import Agent
  cfg = config.load(config_name, list(overrides))
  agent = Agent(cfg, action_size(cfg))
  return agent.heads[module], agent.feat_size


def run_one(config_name: str, module: str, rows: int, repeats: int, overrides=()) -> dict:
  """Times one head's value-and-grad on `rows` random features; returns the row."""
  head, in_dim = build_head(config_name, module, overrides)
  x = jax.random.normal(jax.random.PRNGKey(rows), (rows, in_dim), jnp.float32)
  params = head.init(jax.random.PRNGKey(0), x)
  n_params = sum(int(np.prod(a.shape)) for a in jax.tree_util.tree_leaves(params))
  loss = lambda p, x: jnp.mean(jnp.square(head.apply(p, x)))
  fwd_bwd = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
  med, times = time_fn(fwd_bwd, params, x, warmup=3, repeats=repeats)
  return dict(bench='layers', config=config_name, module=module, kind=head.kind,
              width=head.width, depth=head.depth, rows=rows, params=n_params, median_s=med,
              times_s=times)


def main():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--groups', nargs='+', choices=sorted(GROUPS), default=['pred', 'ac'])
  p.add_argument('--rows', type=int, nargs='+', default=[16 * 64, 1024 * 16])
  p.add_argument('--repeats', type=int, default=20)
  p.add_argument('--out', default=None)
  args = p.parse_args()
  dev, rev = device_name(), commit()
  print(f'# device: {dev}  commit: {rev}')
  print(f'{"config":10s} {"module":7s} {"kind":8s} {"rows":>6s} {"params":>9s} {"ms":>8s} '
        f'{"x base":>6s}')
  for group in args.groups:
    module, names = GROUPS[group]
    for rows in args.rows:
      base_s = None
      for name in names:
        row = run_one(name, module, rows, args.repeats)
        base_s = base_s or row['median_s']
        print(f'{name:10s} {module:7s} {row["kind"]:8s} {rows:6d} {row["params"]:9d} '
              f'{1e3 * row["median_s"]:8.3f} {row["median_s"] / base_s:6.2f}', flush=True)
        write_jsonl(args.out, dict(row, group=group, device=dev, commit=rev,
                                   date=datetime.date.today().isoformat()))


if __name__ == '__main__':
  main()
