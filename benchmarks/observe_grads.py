"""How far the posterior scan's gradients move between its implementations, at a config's sizes.

python benchmarks/observe_grads.py --configs baseline --impls manual pallas

The tests check train.observe_impl's 'manual' and 'pallas' against autodiff in float32 at small
sizes. In bfloat16 the implementations round in different places (the hand-written forms
accumulate in float32 and round less), so their gradients differ by more than float32's;
this prints by how much, beside the yardstick of what bfloat16 itself does to autodiff's
gradient (autodiff in bfloat16 against autodiff in float32). Per parameter tensor of the RSSM
and for the embeddings: the relative error ||g - g_ref|| / ||g_ref|| against the float32
autodiff gradient, as the median and maximum over tensors. The loss is a fixed random
projection of the states, posterior and prior logits on one batch of the update's shapes.
"""

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def gradients(name, overrides, seed=0):
  import jax
  import jax.numpy as jnp
  from benchmarks.update import fake_batch
  from mjx_kandreamer import agent as agent_lib
  from mjx_kandreamer import config
  cfg = config.load(name, overrides)
  agent = agent_lib.Agent(cfg, 6)
  params = jax.jit(agent.init_params)(jax.random.PRNGKey(seed))
  batch = fake_batch(cfg, jax.random.PRNGKey(1))
  start, prev, obs = agent._split_context(batch)
  embed = jax.jit(lambda p, x: agent.encoder.apply({'params': p}, x))(params['encoder'], obs['image'])
  embed = embed.astype(jnp.float32)
  b, t = obs['is_first'].shape
  m = cfg.model
  ks = jax.random.split(jax.random.PRNGKey(7), 3)
  w_deter = jax.random.normal(ks[0], (b, t, m.deter))
  w_post = jax.random.normal(ks[1], (b, t, m.stoch, m.classes))
  w_prior = jax.random.normal(ks[2], (b, t, m.stoch, m.classes))

  def loss(p, e):
    states, post, prior, _ = agent.observe(p, start, prev, e, obs['is_first'], jax.random.PRNGKey(2))
    return (jnp.sum(states.deter * w_deter) + jnp.sum(post * w_post)
            + jnp.sum(jnp.tanh(prior) * w_prior)) / (b * t)

  grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(params['rssm'], embed)
  return {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(grads)}


def relative_errors(grads, ref):
  import numpy as np
  out = {}
  for k, r in ref.items():
    r = np.asarray(r, np.float64)
    g = np.asarray(grads[k], np.float64)
    out[k] = float(np.linalg.norm(g - r) / max(np.linalg.norm(r), 1e-30))
  return out


def main(argv=None):
  import numpy as np
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--configs', nargs='+', default=['baseline'])
  p.add_argument('--impls', nargs='+', default=['manual'], choices=['manual', 'pallas'])
  p.add_argument('--set', dest='overrides', action='append', default=[])
  args = p.parse_args(argv)
  for name in args.configs:
    f32 = ['model.compute_dtype=float32']
    ref = gradients(name, args.overrides + f32)
    runs = {'autodiff bf16': args.overrides}
    runs.update({f'{impl} bf16': args.overrides + [f'train.observe_impl={impl}'] for impl in args.impls})
    runs.update({f'{impl} f32': args.overrides + f32 + [f'train.observe_impl={impl}'] for impl in args.impls})
    for label, overrides in runs.items():
      errs = relative_errors(gradients(name, overrides), ref)
      vals = np.array(list(errs.values()))
      worst = max(errs, key=errs.get)
      print(json.dumps(dict(config=name, run=label, against='autodiff f32',
                            median_rel_err=float(np.median(vals)), max_rel_err=float(vals.max()),
                            worst=worst)), flush=True)


if __name__ == '__main__':
  main()
