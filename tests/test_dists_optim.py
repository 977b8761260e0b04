"""Hand-computed values for DreamerV3's transforms, distributions and optimizer."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import dists, optim

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_symlog_symexp_values_and_inverse():
  x = jnp.array([-10.0, -1.0, 0.0, 1.0, np.e - 1])
  np.testing.assert_allclose(dists.symlog(x), [-np.log(11), -np.log(2), 0, np.log(2), 1.0], rtol=1e-6)
  np.testing.assert_allclose(dists.symexp(dists.symlog(x)), x, rtol=1e-5, atol=1e-6)


def test_twohot_encoding_by_hand():
  bins = jnp.array([-2.0, 0.0, 1.0, 5.0])
  enc = np.asarray(dists.twohot_encode(jnp.array([0.25, 3.0, -5.0, 9.0, 1.0]), bins))
  np.testing.assert_allclose(enc[0], [0, 0.75, 0.25, 0])     # 0.25 between 0 and 1
  np.testing.assert_allclose(enc[1], [0, 0, 0.5, 0.5])       # 3 halfway between 1 and 5
  np.testing.assert_allclose(enc[2], [1, 0, 0, 0])           # clipped below
  np.testing.assert_allclose(enc[3], [0, 0, 0, 1])           # clipped above
  np.testing.assert_allclose(enc[4], [0, 0, 1, 0], atol=1e-7)


def test_twohot_bins_and_mean():
  bins = dists.twohot_bins()
  assert bins.shape == (255,) and float(bins[127]) == 0.0
  np.testing.assert_allclose(float(bins[-1]), np.expm1(20.0), rtol=1e-5)
  # Zero logits (a zero-initialised output layer) predict exactly 0: the bins are symmetric.
  assert float(dists.TwoHot(jnp.zeros(255), bins).mean()) == 0.0
  # Logits equal to log of a two-hot target give back the target's value.
  target = dists.twohot_encode(jnp.array(3.7), bins)
  head = dists.TwoHot(jnp.log(target + 1e-30), bins)
  np.testing.assert_allclose(float(head.mean()), 3.7, rtol=1e-4)
  np.testing.assert_allclose(float(head.log_prob(jnp.array(3.7))),
                             float(jnp.sum(target * jnp.log(target + 1e-30))), atol=1e-4)


def test_unimix_and_straight_through():
  probs = dists.unimix_probs(jnp.array([0.0, np.log(3.0)]), 0.01)
  np.testing.assert_allclose(probs, [0.99 * 0.25 + 0.005, 0.99 * 0.75 + 0.005], rtol=1e-6)
  sample = dists.straight_through_sample(jax.random.PRNGKey(0), probs)
  assert set(np.asarray(sample).round(6).tolist()) <= {0.0, 1.0}
  grad = jax.grad(lambda l: dists.straight_through_sample(
      jax.random.PRNGKey(0), dists.unimix_probs(l, 0.01))[1])(jnp.zeros(2))
  np.testing.assert_allclose(grad, 0.99 * np.array([-0.25, 0.25]), rtol=1e-5)


def test_straight_through_from_noise_samples_the_categorical():
  # Gumbel-max: argmax(log p + g) over pre-drawn noise has frequencies p (200k draws: the
  # standard error of each frequency is under 1.1e-3).
  probs = jnp.array([0.1, 0.2, 0.3, 0.4])
  gumbel = jax.random.gumbel(jax.random.PRNGKey(0), (200_000, 4))
  freq = np.asarray(dists.straight_through_from_noise(gumbel, probs)).mean(0)
  np.testing.assert_allclose(freq, probs, atol=5e-3)


def test_twohot_encode_matches_binary_search():
  # compare_all must place every value, the bins themselves and values outside included, as
  # jnp.searchsorted's binary search does.
  bins = dists.twohot_bins(255, -20.0, 20.0)
  x = jnp.concatenate([jax.random.normal(jax.random.PRNGKey(1), (1000,)) * 50, bins[::7],
                       jnp.array([-1e10, 1e10, 0.0])])
  k = bins.shape[0]
  above = jnp.clip(jnp.searchsorted(bins, x, side='right', method='scan'), 1, k - 1)
  w_hi = jnp.clip((x - bins[above - 1]) / (bins[above] - bins[above - 1]), 0.0, 1.0)
  ref = jax.nn.one_hot(above - 1, k) * (1 - w_hi)[:, None] + jax.nn.one_hot(above, k) * w_hi[:, None]
  np.testing.assert_array_equal(dists.twohot_encode(x, bins), ref)


def test_categorical_kl_and_entropy_by_hand():
  p, q = jnp.array([0.5, 0.5]), jnp.array([0.25, 0.75])
  np.testing.assert_allclose(float(dists.categorical_kl(p, q)),
                             0.5 * np.log(2) + 0.5 * np.log(2 / 3), rtol=1e-6)
  np.testing.assert_allclose(float(dists.categorical_entropy(p)), np.log(2), rtol=1e-6)


def test_bounded_normal():
  d = dists.BoundedNormal(jnp.array([0.0, 100.0]), jnp.array([-2.0, 50.0]))
  np.testing.assert_allclose(d.mean, [0.0, 1.0], atol=1e-6)
  np.testing.assert_allclose(d.std, [0.9 * 0.5 + 0.1, 1.0], rtol=1e-6)
  x = jnp.array([0.55, 1.0])
  ref = -0.5 * (0.55 / 0.55) ** 2 - np.log(0.55) - 0.5 * np.log(2 * np.pi) - 0.5 * np.log(2 * np.pi)
  np.testing.assert_allclose(float(d.log_prob(x)), ref, rtol=1e-5)


def test_agc_by_hand():
  tx = optim.adaptive_grad_clip(0.3)
  params = {'a': jnp.array([3.0, 4.0]), 'b': jnp.array([0.0])}      # ||a|| = 5, ||b|| = 0
  grads = {'a': jnp.array([6.0, 8.0]), 'b': jnp.array([1.0])}       # ||g_a|| = 10 > 0.3 * 5
  out, _ = tx.update(grads, tx.init(params), params)
  np.testing.assert_allclose(out['a'], np.array([6.0, 8.0]) * 1.5 / 10, rtol=1e-6)
  np.testing.assert_allclose(out['b'], [0.3 * 1e-3], rtol=1e-6)     # limit 0.3 * pmin
  small = {'a': jnp.array([0.3, 0.4]), 'b': jnp.array([1e-5])}
  out, _ = tx.update(small, tx.init(params), params)
  np.testing.assert_allclose(out['a'], small['a'])                  # under the limit: unchanged
  with pytest.raises(ValueError, match='params'):
    tx.update(grads, tx.init(params))


def test_laprop_two_steps_by_hand():
  b1, b2, eps = 0.9, 0.999, 1e-20
  tx = optim.scale_by_laprop(b1, b2, eps)
  p = jnp.zeros(1)
  state = tx.init(p)
  g1, g2 = 2.0, -1.0
  s1, state = tx.update(jnp.array([g1]), state)
  nu1 = (1 - b2) * g1 ** 2
  u1 = g1 / np.sqrt(nu1 / (1 - b2))
  mu1 = (1 - b1) * u1
  np.testing.assert_allclose(s1, [mu1 / (1 - b1)], rtol=1e-5)       # = sign(g) on step 1
  s2, state = tx.update(jnp.array([g2]), state)
  nu2 = b2 * nu1 + (1 - b2) * g2 ** 2
  u2 = g2 / np.sqrt(nu2 / (1 - b2 ** 2))
  mu2 = b1 * mu1 + (1 - b1) * u2
  np.testing.assert_allclose(s2, [mu2 / (1 - b1 ** 2)], rtol=1e-5)


def test_full_optimizer_warmup():
  tx = optim.make_optimizer(lr=4e-5, warmup=1000, agc=0.3, eps=1e-20, beta1=0.9, beta2=0.999)
  params = {'w': jnp.ones(3)}
  state = tx.init(params)
  upd, state = tx.update({'w': jnp.full(3, 0.01)}, state, params)
  np.testing.assert_allclose(upd['w'], 0.0)                          # lr(0) = 0
  upd, state = tx.update({'w': jnp.full(3, 0.01)}, state, params)
  np.testing.assert_allclose(upd['w'], -4e-5 * 1 / 1000 * 1.0, rtol=1e-4)


def test_twohot_mean_is_exactly_zero_for_uniform_probabilities_at_any_optimisation_level():
  # A zero-initialised reward / critic head predicts exactly 0. XLA:CPU at its default
  # optimisation level reassociates a sum of mirrored pairs (b_i p_i + b_-i p_-i) into partial
  # sums of terms up to 2e6, leaving ~0.17; the difference form is 0 however it is ordered.
  code = ('import jax, jax.numpy as jnp; from mjx_kandreamer import dists; '
          'b = dists.twohot_bins(255, -20.0, 20.0); '
          'print(float(jax.jit(lambda l: dists.TwoHot(l, b).mean())(jnp.zeros((4, 255))).max()))')
  env = {k: v for k, v in os.environ.items() if k != 'XLA_FLAGS'}
  env.update(JAX_PLATFORMS='cpu', PYTHONPATH=ROOT)
  out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, env=env,
                       timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  assert float(out.stdout.split()[-1]) == 0.0, out.stdout
