"""The baseline update against numbers recorded from an earlier version of the code.

tests/update_reference.json holds, for the smoke-sized baseline (float32) on a fixed synthetic
batch at init: every loss term, the norm of each parameter tensor's gradient and of its change
in one optimizer step (norms: the first LaProp step is ~lr sign(g), whose signs on gradients
at rounding level differ between compilers while their norm does not). A refactor that keeps the function keeps these to
float32 rounding; a change of the model, the losses or the optimizer moves them. Record anew
(only for a deliberate change of the function) with:

  python tests/test_update_reference.py --record
"""

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from mjx_kandreamer import agent as agent_lib
from mjx_kandreamer import config

PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'update_reference.json')
OVERRIDES = ('train.batch_size=3', 'train.batch_length=6', 'ac.imag_horizon=4', 'run.video_every=0')
ACTIONS = 6


def synthetic_batch(cfg):
  """Random uint8 frames, actions, rewards; an episode start mid-sequence and an episode end;
  a live start state in the context step (threefry keys give the same draws on any machine)."""
  m, tr = cfg.model, cfg.train
  b, t = tr.batch_size, tr.batch_length + tr.replay_context
  k = jax.random.split(jax.random.PRNGKey(7), 5)
  size = cfg.env.image_size
  is_first = jnp.zeros((b, t), bool).at[1, 3].set(True)
  is_last = jnp.zeros((b, t), bool).at[2, 4].set(True)
  stoch = jax.nn.one_hot(jax.random.randint(k[4], (b, t, m.stoch), 0, m.classes), m.classes)
  return {
      'image': jax.random.randint(k[0], (b, t, size, size, 3), 0, 256).astype(jnp.uint8),
      'action': jax.random.uniform(k[1], (b, t, ACTIONS), minval=-1.0, maxval=1.0),
      'reward': jax.random.uniform(k[2], (b, t)),
      'is_first': is_first, 'is_last': is_last, 'is_terminal': jnp.zeros((b, t), bool),
      'deter': jax.random.normal(k[3], (b, t, m.deter)), 'stoch': stoch,
  }


def fingerprint() -> dict:
  cfg = config.load('smoke', list(OVERRIDES))
  agent = agent_lib.Agent(cfg, ACTIONS)
  state = jax.jit(agent.init_state)(jax.random.PRNGKey(0))
  batch = synthetic_batch(cfg)
  key = jax.random.PRNGKey(3)
  grads, (metrics, _, _) = jax.jit(jax.grad(agent.loss, has_aux=True))(
      state.params, state.slow_critic, state.retnorm, batch, key)
  new_state, _, _ = jax.jit(agent.update)(state, batch, key)
  name = lambda path: '/'.join(str(p.key) for p in path)
  norms = lambda tree: {name(p): float(jnp.linalg.norm(x.astype(jnp.float32)))
                        for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}
  step = jax.tree_util.tree_map(lambda a, b: a - b, new_state.params, state.params)
  return {'losses': {k: float(v) for k, v in metrics.items() if k.startswith('loss/')},
          'grad_norms': norms(grads), 'step_norms': norms(step)}


def test_baseline_update_equals_the_recorded_numbers():
  with open(PATH) as f:
    want = json.load(f)
  got = fingerprint()
  for part in ('losses', 'grad_norms', 'step_norms'):
    assert sorted(got[part]) == sorted(want[part]), part
    for k, v in want[part].items():
      np.testing.assert_allclose(got[part][k], v, rtol=2e-4, atol=1e-7, err_msg=f'{part} {k}')


if __name__ == '__main__':
  if sys.argv[1:] != ['--record']:
    raise SystemExit(__doc__)
  os.environ.setdefault('JAX_PLATFORMS', 'cpu')
  with open(PATH, 'w') as f:
    json.dump(fingerprint(), f, indent=1, sort_keys=True)
    f.write('\n')
  print(f'wrote {PATH}')
