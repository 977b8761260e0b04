"""How far the posterior scan's gradients move between its implementations, at a config's sizes.

python benchmarks/observe_grads.py --configs baseline

The tests check the agent's posterior scan (rssm_manual.py, the hand-written backward) against
autodiff of rssm.observe in float32 at small sizes. In bfloat16 the two round in different
places (the hand-written form accumulates in float32 and rounds less), so their gradients differ
by more than float32's; this prints by how much, beside the yardstick of what bfloat16 itself
does to autodiff's gradient (autodiff in bfloat16 against autodiff in float32). Per parameter
tensor of the RSSM and for the embeddings: the relative error ||g - g_ref|| / ||g_ref|| against
the float32 autodiff gradient, as the median and maximum over tensors. The loss is a fixed
random projection of the states, posterior and prior logits on one batch of the update's shapes.
"""

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def gradients(name, overrides, scan='manual', seed=0):
  """{tensor path: gradient} of the fixed loss through the agent's scan ('manual') or through
  autodiff of rssm.observe ('autodiff')."""
  import jax
  import jax.numpy as jnp
  from benchmarks.update import scan_inputs
  from mjx_kandreamer import agent as agent_lib
  from mjx_kandreamer import config
  cfg = config.load(name, overrides)
  from benchmarks.common import action_size
  agent = agent_lib.Agent(cfg, action_size(cfg))
  params, start, prev, obs, embed = scan_inputs(agent, cfg, seed)
  embed = embed.astype(jnp.float32)
  b, t = obs['is_first'].shape
  m = cfg.model
  ks = jax.random.split(jax.random.PRNGKey(7), 3)
  w_deter = jax.random.normal(ks[0], (b, t, m.deter))
  w_post = jax.random.normal(ks[1], (b, t, m.stoch, m.classes))
  w_prior = jax.random.normal(ks[2], (b, t, m.stoch, m.classes))

  observe = agent.observe if scan == 'manual' else agent.observe_autodiff

  def loss(p, e):
    states, post, prior, _ = observe(p, start, prev, e, obs['is_first'], jax.random.PRNGKey(2))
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
  p.add_argument('--set', dest='overrides', action='append', default=[])
  args = p.parse_args(argv)
  for name in args.configs:
    # Every run names its dtype: the config's default is not the yardstick.
    dtype = {'bf16': 'impl.compute_dtype=bfloat16', 'f32': 'impl.compute_dtype=float32'}
    ref = gradients(name, args.overrides + [dtype['f32']], 'autodiff')
    for scan, dt in [('autodiff', 'bf16'), ('manual', 'bf16'), ('manual', 'f32')]:
      label = f'{scan} {dt}'
      errs = relative_errors(gradients(name, args.overrides + [dtype[dt]], scan), ref)
      vals = np.array(list(errs.values()))
      worst = max(errs, key=errs.get)
      print(json.dumps(dict(config=name, run=label, against='autodiff f32',
                            median_rel_err=float(np.median(vals)), max_rel_err=float(vals.max()),
                            worst=worst)), flush=True)


if __name__ == '__main__':
  main()
