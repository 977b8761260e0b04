"""DreamerV3's optimizer as optax transformations: AGC(0.3) then LaProp, linear warm-up.

1. AGC per parameter tensor: g *= 1 / max(1, ||g|| / (clip * max(pmin, ||p||))).
2. LaProp: nu = b2 nu + (1 - b2) g^2; u = g / (sqrt(nu / (1 - b2^t)) + eps);
   mu = b1 mu + (1 - b1) u; step = mu / (1 - b1^t).
3. Learning rate from 0 to `lr` linearly over `warmup` updates (optax.linear_schedule, so the
   very first update has rate 0); no weight decay, no global-norm clip.

`make_optimizer` writes these as three optax transformations over the parameter tree: the
readable reference. `make_packed_optimizer` computes the same on every tensor at once, the
tensors packed end to end in one float32 vector (`pack`): AGC's per-tensor norms are one
reduction over fixed-size chunks and a segment sum, and LaProp and the learning rate are the
same two transformations applied to that vector (two packed moment vectors). On a GPU the
tree form runs a few kernels per tensor (90 tensors in the baseline: ~400 launches per update);
the packed form a handful.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

CHUNK = 256   # pack(): each tensor starts at a multiple of this, zero-padded up to the next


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


# ------------------------------------------------------------------ packed: all tensors at once

def _sizes(tree, chunk: int):
  """Per leaf: (size, size padded up to a multiple of `chunk`)."""
  sizes = [int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree)]
  return sizes, [-(-n // chunk) * chunk or chunk for n in sizes]


def pack(tree, chunk: int = CHUNK) -> jax.Array:
  """The leaves of `tree` as one float32 vector, each flattened and zero-padded to a multiple
  of `chunk` (a leaf of size 0 takes one chunk of zeros)."""
  leaves = jax.tree_util.tree_leaves(tree)
  _, padded = _sizes(tree, chunk)
  return jnp.concatenate([jnp.pad(x.reshape(-1).astype(jnp.float32), (0, p - x.size))
                          for x, p in zip(leaves, padded)])


def unpack(flat: jax.Array, like, chunk: int = CHUNK):
  """The inverse of `pack`: a tree shaped and typed like `like`."""
  leaves, treedef = jax.tree_util.tree_flatten(like)
  sizes, padded = _sizes(like, chunk)
  starts = np.concatenate([[0], np.cumsum(padded)[:-1]])
  return jax.tree_util.tree_unflatten(treedef, [
      flat[s:s + n].reshape(x.shape).astype(x.dtype) for x, s, n in zip(leaves, starts, sizes)])


def tensor_norms(flat: jax.Array, like, chunk: int = CHUNK) -> jax.Array:
  """[leaves] the L2 norm of each leaf of a `pack`ed vector: sums of squares per chunk, then
  summed per leaf (the padding is zero)."""
  per_chunk = jnp.sum(jnp.square(flat).reshape(-1, chunk), axis=1)
  leaves = len(jax.tree_util.tree_leaves(like))
  return jnp.sqrt(jax.ops.segment_sum(per_chunk, _leaf_of_chunk(like, chunk), leaves,
                                      indices_are_sorted=True))


def _leaf_of_chunk(like, chunk: int) -> np.ndarray:
  """[chunks] the leaf each chunk of a `pack`ed vector belongs to."""
  _, padded = _sizes(like, chunk)
  return np.repeat(np.arange(len(padded)), np.asarray(padded) // chunk)


def make_packed_optimizer(lr: float, warmup: int, agc: float, eps: float, beta1: float,
                          beta2: float, pmin: float = 1e-3,
                          chunk: int = CHUNK) -> optax.GradientTransformation:
  """`make_optimizer` on the packed tensors: AGC with per-tensor norms of the packed vectors,
  then the same LaProp and learning-rate transformations applied to the one vector (their
  state is two packed moment vectors and the counts). The same updates up to the order of
  float summation in the norms (tests/test_dists_optim.py), returned as a tree."""
  schedule = optax.linear_schedule(0.0, lr, warmup) if warmup > 0 else lr
  inner = optax.chain(scale_by_laprop(beta1, beta2, eps), optax.scale_by_learning_rate(schedule))

  def init(params):
    return inner.init(jnp.zeros(sum(_sizes(params, chunk)[1]), jnp.float32))

  def update(updates, state, params=None):
    if params is None:
      raise ValueError('make_packed_optimizer needs params: call update(grads, state, params)')
    g, p = pack(updates, chunk), pack(params, chunk)
    limit = agc * jnp.maximum(pmin, tensor_norms(p, params, chunk))
    factor = 1.0 / jnp.maximum(1.0, tensor_norms(g, params, chunk) / limit)
    g = (g.reshape(-1, chunk) * factor[_leaf_of_chunk(params, chunk)][:, None]).reshape(-1)
    step, state = inner.update(g, state)
    return unpack(step, updates, chunk), state

  return optax.GradientTransformation(init, update)
