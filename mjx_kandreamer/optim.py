"""DreamerV3's optimizer as optax transformations: AGC(0.3) then LaProp, linear warm-up.

1. AGC per parameter tensor: g *= 1 / max(1, ||g|| / (clip * max(pmin, ||p||))).
2. LaProp: nu = b2 nu + (1 - b2) g^2; u = g / (sqrt(nu / (1 - b2^t)) + eps);
   mu = b1 mu + (1 - b1) u; step = mu / (1 - b1^t).
3. Learning rate from 0 to `lr` linearly over `warmup` updates (optax.linear_schedule, so the
   very first update has rate 0); no weight decay, no global-norm clip.

`make_optimizer` chains the three as optax transformations over the parameter tree.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax


def adaptive_grad_clip(clip: float, pmin: float = 1e-3) -> optax.GradientTransformation:
  """Per-tensor adaptive gradient clipping (DreamerV3's AGC, not optax's unit-wise one)."""

  def init(params):
    del params
    return optax.EmptyState()

  def update(updates, state, params=None):
    if params is None:
      raise ValueError('adaptive_grad_clip needs params: call update(grads, state, params)')

    def clip_one(g, p):
      g_norm = jnp.sqrt(jnp.sum(jnp.square(g.astype(jnp.float32))))
      p_norm = jnp.sqrt(jnp.sum(jnp.square(p.astype(jnp.float32))))
      limit = clip * jnp.maximum(pmin, p_norm)
      return (g / jnp.maximum(1.0, g_norm / limit)).astype(g.dtype)

    return jax.tree_util.tree_map(clip_one, updates, params), state

  return optax.GradientTransformation(init, update)


class LaPropState(NamedTuple):
  count: jax.Array
  mu: optax.Updates
  nu: optax.Updates


def scale_by_laprop(b1: float = 0.9, b2: float = 0.999, eps: float = 1e-20) -> optax.GradientTransformation:
  def init(params):
    zeros = lambda p: jnp.zeros_like(p, jnp.float32)
    return LaPropState(jnp.zeros((), jnp.int32), jax.tree_util.tree_map(zeros, params),
                       jax.tree_util.tree_map(zeros, params))

  def update(updates, state, params=None):
    del params
    count = state.count + 1
    t = count.astype(jnp.float32)
    nu = jax.tree_util.tree_map(lambda n, g: b2 * n + (1 - b2) * jnp.square(g), state.nu, updates)
    nu_hat_scale = 1.0 / (1.0 - b2 ** t)
    u = jax.tree_util.tree_map(lambda g, n: g / (jnp.sqrt(n * nu_hat_scale) + eps), updates, nu)
    mu = jax.tree_util.tree_map(lambda m, x: b1 * m + (1 - b1) * x, state.mu, u)
    step = jax.tree_util.tree_map(lambda m: m / (1.0 - b1 ** t), mu)
    return step, LaPropState(count, mu, nu)

  return optax.GradientTransformation(init, update)


def make_optimizer(lr: float, warmup: int, agc: float, eps: float, beta1: float,
                   beta2: float, pmin: float = 1e-3) -> optax.GradientTransformation:
  """AGC -> LaProp -> -lr(t); every value from the config (configs/)."""
  schedule = optax.linear_schedule(0.0, lr, warmup) if warmup > 0 else lr
  return optax.chain(adaptive_grad_clip(agc, pmin), scale_by_laprop(beta1, beta2, eps),
                     optax.scale_by_learning_rate(schedule))
