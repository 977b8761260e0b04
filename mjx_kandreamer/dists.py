"""DreamerV3's output distributions and transforms, in float32.

- symlog / symexp squashing;
- two-hot regression over 255 bins placed at symexp(linspace(-20, 20, 255)), the target
  interpolated in raw space between its two neighbouring bins (reward and critic heads);
- categorical latents with 1% unimix and straight-through one-hot samples;
- the bounded normal actor: mean = tanh(.), std = (max - min) * sigmoid(. + 2) + min.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def symlog(x):
  return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x):
  return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def twohot_bins(num_bins: int = 255, low: float = -20.0, high: float = 20.0) -> jax.Array:
  """symexp(linspace(low, high, K)); for symmetric odd K built exactly symmetric around 0, so
  that uniform probabilities (a zero-initialised output layer) predict exactly 0."""
  if num_bins % 2 == 1 and low == -high:
    half = symexp(jnp.linspace(low, 0.0, (num_bins + 1) // 2, dtype=jnp.float32))
    return jnp.concatenate([half, -half[:-1][::-1]])
  return symexp(jnp.linspace(low, high, num_bins, dtype=jnp.float32))


def twohot_encode(x, bins):
  """Two-hot weights [..., K] of scalars x [...]: linear interpolation between neighbours."""
  x = jnp.asarray(x, jnp.float32)
  k = bins.shape[0]
  # compare_all: one fused comparison against the 255 bins instead of jnp.searchsorted's
  # default binary search, a sequential loop of 8 steps on the GPU.
  above = jnp.clip(jnp.searchsorted(bins, x, side='right', method='compare_all'), 1, k - 1)
  below = above - 1
  lo, hi = bins[below], bins[above]
  w_hi = jnp.clip((x - lo) / (hi - lo), 0.0, 1.0)
  return (jax.nn.one_hot(below, k) * (1.0 - w_hi)[..., None]
          + jax.nn.one_hot(above, k) * w_hi[..., None])


def _mirrored(bins) -> bool:
  """Whether concrete odd-sized bins satisfy b[m - j] = -b[m + j] and b[m] = 0."""
  b = np.asarray(bins)
  return bool(b[len(b) // 2] == 0 and np.array_equal(b[:len(b) // 2], -b[len(b) // 2 + 1:][::-1]))


class TwoHot:
  """Discrete regression head: logits [..., K] over `bins`; mean = sum_i p_i b_i."""

  def __init__(self, logits, bins):
    self.logits = jnp.asarray(logits, jnp.float32)
    self.bins = bins

  def mean(self):
    """sum_i p_i b_i. For bins mirrored around 0 (twohot_bins' odd K) it is computed as
    sum_{i > m} (p_i - p_mirror(i)) b_i + p_m b_m: the same sum, exactly 0 for uniform
    probabilities however the compiler orders the reduction (the bins reach +-5e8, so a plain
    sum, or the mirrored pairs reassociated, leaves a rounding error of order 0.1-1)."""
    probs = jax.nn.softmax(self.logits, -1)
    k = self.bins.shape[0]
    if k % 2 == 0 or not _mirrored(self.bins):
      return jnp.sum(probs * self.bins, -1)
    m = k // 2
    diff = probs[..., m + 1:] - probs[..., :m][..., ::-1]
    return jnp.sum(diff * self.bins[m + 1:], -1) + probs[..., m] * self.bins[m]

  def log_prob(self, x):
    target = jax.lax.stop_gradient(twohot_encode(x, self.bins))
    return jnp.sum(target * jax.nn.log_softmax(self.logits, -1), -1)


def unimix_probs(logits, unimix: float):
  """(1 - unimix) softmax + unimix / K."""
  probs = jax.nn.softmax(jnp.asarray(logits, jnp.float32), -1)
  return (1.0 - unimix) * probs + unimix / probs.shape[-1]


def straight_through_sample(key, probs):
  """One-hot sample whose gradient is that of `probs` (onehot + probs - sg(probs))."""
  return straight_through_from_noise(jax.random.gumbel(key, probs.shape, jnp.float32), probs)


def straight_through_from_noise(gumbel, probs):
  """`straight_through_sample` with its Gumbel noise drawn beforehand (the Gumbel-max trick:
  argmax(log p + g) is a sample of p). The scans draw the noise of all steps at once, which
  keeps the random-number kernels out of their sequential bodies."""
  idx = jnp.argmax(jnp.log(probs) + gumbel, axis=-1)
  onehot = jax.nn.one_hot(idx, probs.shape[-1], dtype=probs.dtype)
  return onehot + probs - jax.lax.stop_gradient(probs)


def categorical_kl(p_probs, q_probs):
  """KL[p || q] summed over the last axis."""
  return jnp.sum(p_probs * (jnp.log(p_probs) - jnp.log(q_probs)), -1)


def categorical_entropy(probs):
  return -jnp.sum(probs * jnp.log(probs), -1)


class BoundedNormal:
  """Diagonal normal with mean tanh(mean_raw) and std in [min_std, max_std]."""

  def __init__(self, mean_raw, std_raw, min_std: float = 0.1, max_std: float = 1.0):
    self.mean = jnp.tanh(jnp.asarray(mean_raw, jnp.float32))
    self.std = (max_std - min_std) * jax.nn.sigmoid(jnp.asarray(std_raw, jnp.float32) + 2.0) + min_std

  def sample(self, key):
    return self.sample_from_noise(jax.random.normal(key, self.mean.shape))

  def sample_from_noise(self, eps):
    """mean + std * eps for standard-normal eps drawn beforehand (see straight_through_from_noise)."""
    return self.mean + self.std * eps

  def log_prob(self, x):
    z = (x - self.mean) / self.std
    return jnp.sum(-0.5 * z * z - jnp.log(self.std) - 0.5 * np.log(2 * np.pi), -1)

  def entropy(self):
    return jnp.sum(0.5 + 0.5 * np.log(2 * np.pi) + jnp.log(self.std), -1)
