"""The posterior scan with a hand-written backward (rssm_manual.py): the same values and
gradients as autodiff of rssm.observe, resets mid-sequence and a live start state included."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import rssm as rssm_lib
from mjx_kandreamer import rssm_manual

D, H, S, C, G, A, E = 16, 8, 4, 3, 4, 2, 5


def _make(d, h, s, c, g):
  net = rssm_lib.RSSM(deter=d, hidden=h, stoch=s, classes=c, blocks=g)
  state = rssm_lib.RSSMState(jnp.zeros((2, d)), jnp.zeros((2, s, c)))
  params = net.init(jax.random.PRNGKey(0), state, jnp.zeros((2, A)), jnp.zeros((2, E)),
                    jnp.zeros((2,), bool), jax.random.PRNGKey(1))
  # Non-zero biases and norm scales, so that every term of the backward is exercised.
  leaves, tree = jax.tree_util.tree_flatten(params)
  keys = jax.random.split(jax.random.PRNGKey(2), len(leaves))
  leaves = [x + 0.3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)]
  return net, jax.tree_util.tree_unflatten(tree, leaves)


@pytest.fixture(scope='module')
def model():
  return _make(D, H, S, C, G)


def _inputs(net, b, t):
  d, s, c = net.deter, net.stoch, net.classes
  acts = jax.random.normal(jax.random.PRNGKey(5), (b, t, A))
  embs = jax.random.normal(jax.random.PRNGKey(6), (b, t, E))
  # Row 0 starts from the given state (no reset at t = 0); rows reset mid-sequence.
  first = jnp.zeros((b, t), bool).at[1:, 0].set(True).at[0, 3].set(True).at[2, 4].set(True)
  start = rssm_lib.RSSMState(jax.random.normal(jax.random.PRNGKey(7), (b, d)),
                             jax.nn.one_hot(jax.random.randint(jax.random.PRNGKey(8), (b, s), 0, c), c))
  return acts, embs, first, start


def _loss_fn(net, first, scan):
  b, t = first.shape
  d, s, c = net.deter, net.stoch, net.classes
  shapes = [(b, t, d), (b, t, s, c), (b, t, s, c), (b, t, s, c), (b, d), (b, s, c)]
  w = [jax.random.normal(jax.random.PRNGKey(10 + i), s) for i, s in enumerate(shapes)]

  def loss(p, e, a, s0):
    out = scan(net, p, s0, a, e, first, jax.random.PRNGKey(9), unroll=2)
    states, post, prior, last = out
    value = (jnp.sum(states.deter * w[0]) + jnp.sum(states.stoch * w[1]) + jnp.sum(post * w[2])
             + jnp.sum(jnp.tanh(prior) * w[3]) + jnp.sum(last.deter * w[4])
             + jnp.sum(last.stoch * w[5]))
    return value, out
  return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True))


def test_manual_backward_equals_autodiff(model, b=3, t=6, atol=2e-5):
  net, params = model
  acts, embs, first, start = _inputs(net, b, t)
  (v_ref, out_ref), g_ref = _loss_fn(net, first, rssm_lib.observe)(params, embs, acts, start)
  (v_new, out_new), g_new = _loss_fn(net, first, rssm_manual.observe_manual)(params, embs, acts, start)
  for r, n in zip(jax.tree_util.tree_leaves(out_ref), jax.tree_util.tree_leaves(out_new)):
    np.testing.assert_allclose(n, r, rtol=1e-5, atol=atol)
  flat_ref, tree_ref = jax.tree_util.tree_flatten(g_ref)
  flat_new, tree_new = jax.tree_util.tree_flatten(g_new)
  assert tree_ref == tree_new
  for r, n in zip(flat_ref, flat_new):
    scale = float(jnp.max(jnp.abs(r))) + 1e-6
    assert float(jnp.max(jnp.abs(n - r))) <= 2e-5 * scale + atol, (scale, float(jnp.max(jnp.abs(n - r))))
  d_start = g_ref[3]
  assert float(jnp.max(jnp.abs(d_start.deter))) > 1e-3      # the start state's gradient is live
  assert float(jnp.max(jnp.abs(d_start.stoch))) > 1e-3


def test_backward_step_is_the_vjp_of_forward_step(model):
  # The hand-written chain rule of one step against jax.vjp of the step's own forward.
  net, params = model
  dims = rssm_manual.dims_of(net)
  w = rssm_manual.step_weights(params, dims)
  r = 4
  ks = jax.random.split(jax.random.PRNGKey(3), 8)
  deter = jax.random.normal(ks[0], (r, D))
  stoch = jax.nn.softmax(jax.random.normal(ks[1], (r, S, C)))
  keep = jnp.array([[1.0], [0.0], [1.0], [1.0]])
  a_feat = jax.random.normal(ks[2], (r, H))
  e_proj = jax.random.normal(ks[3], (r, H))
  gumbel = jax.random.gumbel(ks[4], (r, S, C))
  cts = (jax.random.normal(ks[5], (r, D)), jax.random.normal(ks[6], (r, S, C)),
         jax.random.normal(ks[7], (r, S, C)))

  def f(h, z):
    h2, _, logits, res = rssm_manual.forward_step(w, dims, h, z, keep, a_feat, e_proj, gumbel)
    probs = dists_probs(logits)
    return h2, probs, logits        # the straight-through sample's gradient is that of probs
  dists_probs = lambda l: (1 - dims.unimix) * jax.nn.softmax(l, -1) + dims.unimix / C
  _, vjp = jax.vjp(f, deter, stoch)
  ref = vjp(cts)
  _, _, _, res = rssm_manual.forward_step(w, dims, deter, stoch, keep, a_feat, e_proj, gumbel)
  got = rssm_manual.backward_step(w, dims, res, *cts)
  for n, rf in zip(got, ref):
    np.testing.assert_allclose(n, rf, rtol=1e-5, atol=1e-5)
  assert np.all(np.asarray(got[0][1]) == 0)               # the reset row passes nothing back


def test_more_posterior_layers_are_named():
  deep = rssm_lib.RSSM(deter=D, hidden=H, stoch=S, classes=C, blocks=G, obs_layers=2)
  with pytest.raises(ValueError, match='model.obs_layers'):
    rssm_manual.dims_of(deep)
  from mjx_kandreamer import config
  with pytest.raises(config.ConfigError, match='model.obs_layers'):
    config.load('smoke', ['model.obs_layers=2'])


def test_bf16_runs_on_the_cpu_when_the_scan_unrolls_whole():
  # XLA:CPU has no top-level bf16 x bf16 -> f32 product (layers.einsum); with the scan unrolled
  # whole (unroll >= T) the products leave the loop. Both forms must still run, and agree.
  net = rssm_lib.RSSM(deter=64, hidden=16, stoch=4, classes=16, blocks=2, dtype=jnp.bfloat16)
  state = rssm_lib.RSSMState(jnp.zeros((2, 64)), jnp.zeros((2, 4, 16)))
  params = net.init(jax.random.PRNGKey(0), state, jnp.zeros((2, A)), jnp.zeros((2, E)),
                    jnp.zeros((2,), bool), jax.random.PRNGKey(1))
  acts, embs, first, start = _inputs(net, 2, 3)
  grads = []
  for scan in (rssm_lib.observe, rssm_manual.observe_manual):
    def loss(p):
      states, post, _, _ = scan(net, p, start, acts, embs, first, jax.random.PRNGKey(9), unroll=4)
      return jnp.sum(states.deter) + jnp.sum(post)
    grads.append(jax.jit(jax.grad(loss))(params))
  for a, b in zip(*(jax.tree_util.tree_leaves(g) for g in grads)):
    assert np.all(np.isfinite(np.asarray(a)))
    np.testing.assert_allclose(b, a, rtol=2e-2, atol=2e-2 * (float(jnp.max(jnp.abs(a))) + 1e-6))


def test_manual_scan_under_vmap_equals_each_seed_alone(model):
  # train.py --seeds K vmaps the update, the custom vjp of the scan included.
  net, params = model
  acts, embs, first, start = _inputs(net, 2, 3)
  keys = jax.random.split(jax.random.PRNGKey(3), 2)

  def run(p, key):
    loss = lambda q: jnp.sum(rssm_manual.observe_manual(net, q, start, acts, embs, first, key)[0].deter)
    return jax.value_and_grad(loss)(p)
  stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, 1.1 * x]), params)
  both = jax.jit(jax.vmap(run))(stacked, keys)
  for i, scale in enumerate((1.0, 1.1)):
    alone = jax.jit(run)(jax.tree_util.tree_map(lambda x: scale * x, params), keys[i])
    for b, a in zip(jax.tree_util.tree_leaves(both), jax.tree_util.tree_leaves(alone)):
      np.testing.assert_allclose(b[i], a, rtol=1e-5, atol=1e-5)
