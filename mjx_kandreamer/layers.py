"""DreamerV3's layer primitives: its init, RMSNorm, Linear, block-diagonal Linear, and matrix
products in a compute dtype with float32 accumulation.

Init (official `embodied/jax/nets.py`, `Initializer` and `compute_fans`): a kernel is a
truncated normal on [-2, 2] times 1.1368 / sqrt(fan_in), where fan_in multiplies every axis but
the last: [in, out] -> in, a conv [k, k, in, out] -> k k in, a block-diagonal [G, I, O] -> G I
(all of the layer's inputs). The truncated normal's std is 0.8796, so the kernel's std is
1 / sqrt(fan_in). Biases start at zero, RMSNorm scales at one.

Parameters are float32; products run in the compute dtype (`dtype`); norms in float32.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

RMS_EPS = 1e-4      # DreamerV3's RMSNorm epsilon


def dreamer_init(scale: float = 1.0):
  """DreamerV3's kernel init times `scale` (a head's outscale; 0 gives zeros)."""
  def init(key, shape, dtype=jnp.float32):
    if scale == 0.0:
      return jnp.zeros(shape, dtype)
    std = scale * 1.1368 / np.sqrt(int(np.prod(shape[:-1])))
    return std * jax.random.truncated_normal(key, -2.0, 2.0, shape, dtype)
  return init


def rms_norm(x, scale, eps: float = RMS_EPS, dtype=jnp.float32):
  """x * rsqrt(mean(x^2) + eps) * scale over the last axis, computed in float32."""
  x32 = x.astype(jnp.float32)
  y = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), -1, keepdims=True) + eps) * scale
  return y.astype(dtype)


class RMSNorm(nn.Module):
  """`rms_norm` with a learned scale (DreamerV3's norm: scale only, no shift)."""
  eps: float = RMS_EPS
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    scale = self.param('scale', nn.initializers.ones, (x.shape[-1],), jnp.float32)
    return rms_norm(x, scale, self.eps, self.dtype)


class Linear(nn.Module):
  """Dense layer with DreamerV3's init (times `scale`); float32 parameters, compute in `dtype`."""
  features: int
  dtype: Any = jnp.float32
  scale: float = 1.0

  @nn.compact
  def __call__(self, x):
    return nn.Dense(self.features, dtype=self.dtype, param_dtype=jnp.float32,
                    kernel_init=dreamer_init(self.scale), bias_init=nn.initializers.zeros,
                    name='dense')(x.astype(self.dtype))


class DenseNormAct(nn.Module):
  """Linear -> RMSNorm -> SiLU, DreamerV3's hidden layer."""
  units: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    x = Linear(self.units, self.dtype, name='linear')(x)
    return nn.silu(RMSNorm(dtype=self.dtype, name='norm')(x))


class BlockLinear(nn.Module):
  """Block-diagonal Linear: x [B, G, I] -> [B, G, O] with a kernel [G, I, O] and bias [G * O].
  Its init counts all G * I inputs as fan_in, as the official code does."""
  features_per_block: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    g, i = x.shape[-2:]
    kernel = self.param('kernel', dreamer_init(), (g, i, self.features_per_block), jnp.float32)
    bias = self.param('bias', nn.initializers.zeros, (g * self.features_per_block,), jnp.float32)
    y = jnp.einsum('...gi,gio->...go', x.astype(self.dtype), kernel.astype(self.dtype))
    return y + bias.reshape(g, self.features_per_block).astype(self.dtype)


def einsum(spec: str, a, b, dtype):
  """jnp.einsum(spec, a, b) with a and b rounded to `dtype`, accumulated and returned in
  float32: a bf16 x bf16 -> f32 product on a GPU. XLA:CPU runs that form inside loops but not
  as a top-level library call, so there the rounded operands are widened to float32 first
  (products of two bf16 values are exact in float32: the same sum)."""
  a, b = a.astype(dtype), b.astype(dtype)
  if dtype == jnp.float32:
    return jnp.einsum(spec, a, b)
  widened = lambda: jnp.einsum(spec, a.astype(jnp.float32), b.astype(jnp.float32))
  mixed = lambda: jnp.einsum(spec, a, b, preferred_element_type=jnp.float32)
  return jax.lax.platform_dependent(cpu=widened, default=mixed)


def matmul(a, b, dtype):
  """a @ b (2-D b, any leading axes of a), as `einsum`."""
  return einsum('...i,io->...o', a, b, dtype)
