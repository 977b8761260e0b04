"""Forward + backward time of MLP, KAN and FastKAN backbones at the paper's widths.

python benchmarks/layers.py --out bench_layers.jsonl

Shapes: the input is DreamerV3's feature (deter 2048 + stoch 512 = 2560 at size12m); the
`pred` group is a reward/continue trunk (1 layer; MLP 256, KAN 20, FastKAN 30, Table A1) and
the `ac` group an actor/critic trunk (3 layers; MLP 256, KAN 24, FastKAN 34), each followed by
the 255-bin Linear output. Rows: 16 x 64 (a replayed batch) and 1024 x 15 (imagination).
bf16 compute, float32 parameters; the time is one jitted value-and-grad, warm, synchronised,
median of repeats.
"""

import argparse
import datetime
import os
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.common import commit, device_name, time_fn, write_jsonl
from mjx_kandreamer import nets
from mjx_kandreamer.layers import Linear

GROUPS = {
    'pred': dict(module='reward', depth=1, widths={'mlp': 256, 'kan': 20, 'fastkan': 30}),
    'ac': dict(module='critic', depth=3, widths={'mlp': 256, 'kan': 24, 'fastkan': 34}),
}


class Head(nn.Module):
  trunk: nn.Module

  @nn.compact
  def __call__(self, x):
    return Linear(255, jnp.bfloat16)(self.trunk(x))


def main():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--in-dim', type=int, default=2560)
  p.add_argument('--rows', type=int, nargs='+', default=[16 * 64, 1024 * 15])
  p.add_argument('--repeats', type=int, default=20)
  p.add_argument('--out', default=None)
  args = p.parse_args()
  dev, rev = device_name(), commit()
  print(f'# device: {dev}  commit: {rev}')
  print(f'{"group":5s} {"kind":8s} {"rows":>6s} {"params":>9s} {"ms":>8s} {"x mlp":>6s}')
  for group, spec in GROUPS.items():
    for rows in args.rows:
      mlp_ms = None
      for kind in ('mlp', 'kan', 'fastkan'):
        trunk = nets.make_backbone(spec['module'], kind, spec['widths'][kind], spec['depth'],
                                   dtype=jnp.bfloat16)
        net = Head(trunk)
        x = jax.random.normal(jax.random.PRNGKey(rows), (rows, args.in_dim), jnp.float32)
        params = net.init(jax.random.PRNGKey(0), x)
        n_params = sum(int(np.prod(a.shape)) for a in jax.tree_util.tree_leaves(params))

        @jax.jit
        def fwd_bwd(params, x):
          return jax.value_and_grad(lambda p: jnp.mean(jnp.square(net.apply(p, x).astype(jnp.float32))))(params)

        med, times = time_fn(fwd_bwd, params, x, warmup=3, repeats=args.repeats)
        mlp_ms = mlp_ms or med
        print(f'{group:5s} {kind:8s} {rows:6d} {n_params:9d} {1e3 * med:8.3f} {med / mlp_ms:6.2f}',
              flush=True)
        write_jsonl(args.out, dict(bench='layers', group=group, kind=kind, rows=rows,
                                   width=spec['widths'][kind], depth=spec['depth'],
                                   params=n_params, median_s=med, times_s=times, device=dev,
                                   commit=rev, date=datetime.date.today().isoformat()))


if __name__ == '__main__':
  main()
