"""RSSM: shapes, parameter count in closed form, resets on is_first, scans, KL free bits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import rssm as rssm_lib

D, H, S, C, G, A, E = 16, 8, 4, 3, 4, 2, 5


@pytest.fixture(scope='module')
def model():
  net = rssm_lib.RSSM(deter=D, hidden=H, stoch=S, classes=C, blocks=G)
  state = rssm_lib.RSSMState(jnp.zeros((2, D)), jnp.zeros((2, S, C)))
  params = net.init(jax.random.PRNGKey(0), state, jnp.zeros((2, A)), jnp.zeros((2, E)),
                    jnp.zeros((2,), bool), jax.random.PRNGKey(1))
  return net, params


def test_parameter_count_closed_form(model):
  net, params = model
  lin = lambda i, o: i * o + o
  dna = lambda i: lin(i, H) + H                         # Linear + RMSNorm scale
  expected = (dna(D) + dna(S * C) + dna(A)              # core inputs
              + G * (D // G + 3 * H) * (D // G) + D    # block linear 1 (+ bias)
              + D                                      # core norm
              + G * (D // G) * (3 * D // G) + 3 * D    # gates
              + dna(D) + dna(H) + lin(H, S * C)        # prior: 2 layers + out
              + dna(D + E) + lin(H, S * C))            # posterior: 1 layer + out
  count = sum(int(np.prod(p.shape)) for p in jax.tree_util.tree_leaves(params))
  assert count == expected


def test_obs_step_resets_on_is_first(model):
  net, params = model
  key = jax.random.PRNGKey(2)
  state = rssm_lib.RSSMState(jax.random.normal(key, (2, D)), jax.nn.one_hot(jnp.zeros((2, S), int), C))
  action, embed = jnp.ones((2, A)), jnp.ones((2, E))
  first = jnp.array([True, False])
  out, post, prior = net.apply(params, state, action, embed, first, key, method=net.obs_step)
  zero_state = rssm_lib.RSSMState(jnp.zeros((2, D)), jnp.zeros((2, S, C)))
  ref, _, _ = net.apply(params, zero_state, jnp.zeros((2, A)), embed, first, key, method=net.obs_step)
  np.testing.assert_allclose(out.deter[0], ref.deter[0], atol=1e-6)   # reset row: as from zeros
  assert not np.allclose(out.deter[1], ref.deter[1])                    # kept row: differs
  assert post.shape == prior.shape == (2, S, C)
  np.testing.assert_allclose(np.asarray(out.stoch).sum(-1), 1.0, atol=1e-6)


def test_observe_scan_equals_stepwise_loop(model):
  net, params = model
  b, t = 2, 5
  k = jax.random.PRNGKey(3)
  acts = jax.random.normal(k, (b, t, A))
  embs = jax.random.normal(jax.random.PRNGKey(4), (b, t, E))
  first = jnp.zeros((b, t), bool).at[:, 0].set(True).at[1, 3].set(True)   # a reset mid-sequence
  start = rssm_lib.RSSMState(jnp.zeros((b, D)), jnp.zeros((b, S, C)))
  # observe hoists the action layer and the prior head out of the scan: same values as obs_step.
  states, post, prior, last = rssm_lib.observe(net, params, start, acts, embs, first, k, unroll=2)
  assert states.deter.shape == (b, t, D) and post.shape == (b, t, S, C)
  # The scan draws all steps' Gumbel noise at once (time-major); feed the loop the same noise.
  gumbel = net.apply(params, k, (t, b), method=net.latent_noise)
  state = start
  for i in range(t):
    keep = 1.0 - first[:, i].astype(jnp.float32)[:, None]
    feat = net.apply(params, acts[:, i] * keep, method=net.action_features)
    state, post_i = net.apply(params, state, feat, embs[:, i], first[:, i], gumbel[i],
                              method=net.post_step)
    prior_i = net.apply(params, state.deter, method=net.prior_logits)
    np.testing.assert_allclose(states.deter[:, i], state.deter, atol=1e-5)
    np.testing.assert_allclose(states.stoch[:, i], state.stoch, atol=1e-6)
    np.testing.assert_allclose(post[:, i], post_i, atol=1e-5)
    np.testing.assert_allclose(prior[:, i], prior_i, atol=1e-5)
  np.testing.assert_allclose(last.deter, state.deter, atol=1e-5)


def test_imagine_shapes(model):
  net, params = model
  start = rssm_lib.RSSMState(jnp.zeros((3, D)), jnp.zeros((3, S, C)))
  policy = lambda s, eps: jnp.tanh(s.deter[:, :A]) + 0.0 * eps
  states, actions = rssm_lib.imagine(net, params, start, policy, 4, jax.random.PRNGKey(0), A)
  assert states.deter.shape == (5, 3, D) and actions.shape == (5, 3, A)
  np.testing.assert_allclose(states.deter[0], 0.0)


def test_kl_losses_free_bits_by_hand():
  # Two latents of two classes, unimix off: KL per latent computed by hand.
  post = jnp.log(jnp.array([[[0.9, 0.1], [0.5, 0.5]]]))
  prior = jnp.log(jnp.array([[[0.1, 0.9], [0.5, 0.5]]]))
  kl = 0.9 * np.log(9) + 0.1 * np.log(1 / 9)          # = 0.8 ln 9 = 1.7578
  dyn, rep = rssm_lib.kl_losses(post, prior, unimix=0.0, free_nats=1.0)
  np.testing.assert_allclose(dyn, [kl], rtol=1e-5)
  np.testing.assert_allclose(rep, [kl], rtol=1e-5)
  dyn, _ = rssm_lib.kl_losses(post, post, unimix=0.0, free_nats=1.0)
  np.testing.assert_allclose(dyn, [1.0])                  # under the free nat: clipped to 1
  # dyn trains only the prior, rep only the posterior.
  g_post = jax.grad(lambda p: rssm_lib.kl_losses(p, prior, 0.0)[0].sum())(post)
  g_prior = jax.grad(lambda q: rssm_lib.kl_losses(post, q, 0.0)[1].sum())(prior)
  assert np.all(np.asarray(g_post) == 0) and np.all(np.asarray(g_prior) == 0)


def test_bad_block_count():
  net = rssm_lib.RSSM(deter=10, hidden=4, stoch=2, classes=2, blocks=4)
  with pytest.raises(ValueError, match='rssm.deter'):
    net.init(jax.random.PRNGKey(0), rssm_lib.RSSMState(jnp.zeros((1, 10)), jnp.zeros((1, 2, 2))),
             jnp.zeros((1, 1)), jnp.zeros((1, 1)), jnp.zeros((1,), bool), jax.random.PRNGKey(0))
