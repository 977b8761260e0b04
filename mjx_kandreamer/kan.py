"""Kolmogorov-Arnold layers: B-spline KAN and Gaussian-RBF FastKAN (the paper's Section 4.4).

Both layers put a learnable univariate function on every edge (input i -> output o) and sum
over inputs: y_o = sum_i phi_oi(x_i).

- KAN:     phi(x) = w_b * silu(x) + w_s * sum_j c_j B_j(x), cubic B-splines (k = 3) on a fixed
           uniform grid of G = 8 intervals over [-5, 5]; w_b trainable per edge, initialised
           N(0, (0.5/sqrt(in))^2); w_s = 1/sqrt(in); coefficients [in, out, G + k]
           contracted with the basis by one einsum.
           `spline_scale`: 'fixed' (default) keeps w_s a constant; 'per_edge' makes it a
           trainable [in, out] tensor initialised at 1/sqrt(in) (efficient-kan's standalone
           spline scaler). The paper's Table A1 totals imply 13 trainable values per edge, i.e.
           'per_edge' (configs/kan_*.toml derive it); the text says w_s is "fixed at a value
           scaled by 1/sqrt(D_in)", which 'fixed' follows.
- FastKAN: phi(x) = w_b * b(x) + w_s * sum_k c_k exp(-((x - mu_k)/h)^2), G = 8 fixed centres
           on [-2, 2], h = (hi - lo)/(G - 1); w_b = w_s = 1, the base branch is an ordinary
           Linear of silu(x) (DreamerV3's init, with bias), the RBF features [N, D, G] are
           contracted with weights [D, G, out].
           Input normalisation (our choice, used in every module): RMSNorm with a learned scale
           (DreamerV3's norm, no shift) on the input of the RBF branch only, so that inputs sit
           on the [-2, 2] grid whatever their scale; the base branch sees the raw input, as in
           the reference fast-kan (which uses LayerNorm there).

Grids and centres are constants, not parameters (w_s too, unless spline_scale='per_edge').
The basis [N, D, J] is materialised and contracted with the weights in one einsum. Each basis
is one elementwise function of x (the B-splines as shifted cardinal splines, in closed form),
so XLA computes it in one fusion that writes only the compute-dtype basis. Bases are
computed in float32 whatever the input dtype (a bf16 basis is off by ~1e-2) and cast to the
compute dtype just before the contraction. Any leading batch dimensions are accepted.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mjx_kandreamer.layers import RMS_EPS, RMSNorm, dreamer_init, rms_norm

# The paper's values (Section 4.4); configs/ repeat them per module.
KAN_GRID, KAN_ORDER, KAN_RANGE = 8, 3, (-5.0, 5.0)
FASTKAN_GRID, FASTKAN_RANGE = 8, (-2.0, 2.0)
SPLINE_SCALES = ('fixed', 'per_edge')


def bspline_basis(x, lo: float, hi: float, grid_size: int, order: int) -> jax.Array:
  """Uniform B-spline basis of `order` k on [lo, hi] with `grid_size` G intervals.

  Knots t_j = lo + j h, h = (hi - lo)/G, j = -k .. G + k; the input is clamped to [lo, hi].
  On uniform knots every basis function is the cardinal B-spline shifted,
  B_j(x) = N_k(s_j), s_j = (x - lo)/h + k - j, j = 0 .. G + k - 1, so the basis is one
  elementwise function of x and j (no recursion over levels for XLA to store). Order 0 is
  the indicator of [t_j, t_j+1) (the last interval closed at hi), from the knots themselves.
  Returns float32 [..., G + k].

  Its gradient is the closed form dB_j/dx = (N_{k-1}(s_j) - N_{k-1}(s_j - 1))/h inside
  (lo, hi) and 0 where the input is clamped, lo and hi included: the backward pass keeps only
  x and recomputes it. Being a custom VJP, it has no forward-mode derivative (jax.jvp).
  """
  if grid_size < 1 or order < 0:
    raise ValueError(f'bspline_basis needs grid_size >= 1 and order >= 0, got {grid_size}, {order}')
  if not hi > lo:
    raise ValueError(f'bspline_basis needs hi > lo, got [{lo}, {hi}]')
  return _bspline(jnp.asarray(x), float(lo), float(hi), grid_size, order)


def cardinal_bspline(s, order: int) -> jax.Array:
  """The cardinal B-spline N_k(s) of order k, supported on [0, k + 1), float32:

      N_k(s) = 1/k! sum_i (-1)^i C(k+1, i) max(0, u - i)^k,   u = min(s, k + 1 - s),

  the truncated-power form evaluated on the nearer half (N_k is symmetric about (k+1)/2), so
  that its powers max(0, u - i)^k stay below ((k+1)/2)^k and cancel little in float32.
  N_0 = 1 on [0, 1).
  """
  s = jnp.asarray(s, jnp.float32)
  if order == 0:
    return ((s >= 0) & (s < 1)).astype(jnp.float32)
  u = jnp.minimum(s, order + 1 - s)
  total = jnp.zeros_like(u)
  for i in range((order + 1) // 2 + 1):
    total = total + (-1) ** i * math.comb(order + 1, i) * jnp.maximum(u - i, 0.0) ** order
  return total / math.factorial(order)


def _shifts(x, lo, hi, grid_size, order):
  """(clamped x, s_j = (x - lo)/h + k - j for every basis index j), float32 [..., G + k]."""
  xc = jnp.clip(x.astype(jnp.float32), lo, hi)
  j = np.arange(grid_size + order, dtype=np.float32)
  return xc, (xc[..., None] - lo) * (grid_size / (hi - lo)) + (order - j)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3, 4))
def _bspline(x, lo, hi, grid_size, order):
  xc, s = _shifts(x, lo, hi, grid_size, order)
  if order > 0:                                   # continuous: s's rounding moves it ~1e-7
    return cardinal_bspline(s, order)
  # Piecewise constant: compared with the knots, so that a knot opens its own interval.
  knots = np.asarray(lo + (hi - lo) / grid_size * np.arange(grid_size + 1), np.float32)
  xc = xc[..., None]
  inside = (xc >= knots[:-1]) & (xc < knots[1:])
  return (inside | ((xc >= hi) & (np.arange(grid_size) == grid_size - 1))).astype(jnp.float32)


def _bspline_fwd(x, lo, hi, grid_size, order):
  return _bspline(x, lo, hi, grid_size, order), x


def _bspline_bwd(lo, hi, grid_size, order, x, cotangent):
  if order == 0:                                  # piecewise constant: zero almost everywhere
    return (jnp.zeros_like(x),)
  _, s = _shifts(x, lo, hi, grid_size, order)
  slope = (cardinal_bspline(s, order - 1) - cardinal_bspline(s - 1, order - 1))
  xf = x.astype(jnp.float32)
  inside = (xf > lo) & (xf < hi)
  grad = jnp.sum(cotangent * slope, -1) * (grid_size / (hi - lo))
  return (jnp.where(inside, grad, 0.0).astype(x.dtype),)


_bspline.defvjp(_bspline_fwd, _bspline_bwd)


def rbf_basis(x, lo: float, hi: float, grid_size: int) -> jax.Array:
  """Gaussian RBFs exp(-((x - mu_k)/h)^2), mu = linspace(lo, hi, G), h = (hi - lo)/(G - 1).

  Returns float32 [..., grid_size].
  """
  if grid_size < 2:
    raise ValueError(f'rbf_basis needs grid_size >= 2, got {grid_size}')
  if not hi > lo:
    raise ValueError(f'rbf_basis needs hi > lo, got [{lo}, {hi}]')
  centres = jnp.asarray(np.linspace(lo, hi, grid_size), jnp.float32)
  h = (hi - lo) / (grid_size - 1)
  x = jnp.asarray(x, jnp.float32)[..., None]
  return jnp.exp(-jnp.square((x - centres) / h))


def _flatten(x):
  return x.reshape(-1, x.shape[-1]), x.shape[:-1]


class KAN(nn.Module):
  """B-spline KAN layer [..., in] -> [..., features]."""
  features: int
  grid_size: int = KAN_GRID
  order: int = KAN_ORDER
  grid_range: tuple = KAN_RANGE
  coef_init_scale: float = 0.1
  spline_scale: str = 'fixed'       # 'fixed' | 'per_edge' (see the module docstring)
  dtype: Any = jnp.float32          # compute dtype; parameters stay float32

  @nn.compact
  def __call__(self, x):
    if self.spline_scale not in SPLINE_SCALES:
      raise ValueError(f'KAN spline_scale must be one of {SPLINE_SCALES}, got {self.spline_scale!r}')
    x, lead = _flatten(x)
    d_in, nb = x.shape[-1], self.grid_size + self.order
    base_std = 0.5 / np.sqrt(d_in)
    w_b = self.param('base_weight', nn.initializers.normal(base_std), (d_in, self.features),
                     jnp.float32)
    # Small noise on the coefficients (pykan / efficient-kan fit c to noise of scale ~0.1/G).
    coef = self.param('spline_coef', nn.initializers.normal(self.coef_init_scale / self.grid_size),
                      (d_in, self.features, nb), jnp.float32)
    w_s = 1.0 / np.sqrt(d_in)
    if self.spline_scale == 'per_edge':
      scale = self.param('spline_scale', nn.initializers.constant(w_s), (d_in, self.features),
                         jnp.float32)
      coef, w_s = coef * scale[..., None], 1.0          # folded into the coefficients: one einsum
    base = nn.silu(x.astype(self.dtype)) @ w_b.astype(self.dtype)
    basis = bspline_basis(x, *self.grid_range, self.grid_size, self.order).astype(self.dtype)
    spline = jnp.einsum('nib,iob->no', basis, coef.astype(self.dtype))
    y = base + (w_s * spline).astype(self.dtype)
    return y.reshape(*lead, self.features)


class FastKAN(nn.Module):
  """Gaussian-RBF FastKAN layer [..., in] -> [..., features]."""
  features: int
  grid_size: int = FASTKAN_GRID
  grid_range: tuple = FASTKAN_RANGE
  input_norm: bool = True           # RMSNorm of one feature keeps only its sign: off for 1-D inputs
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    x, lead = _flatten(x)
    d_in = x.shape[-1]
    normed = RMSNorm(dtype=jnp.float32, name='rbf_norm')(x) if self.input_norm else x
    w = self.param('rbf_weight', dreamer_init(), (d_in, self.grid_size, self.features),
                   jnp.float32)
    basis = rbf_basis(normed, *self.grid_range, self.grid_size).astype(self.dtype)  # [N, D, G]
    rbf = jnp.einsum('ndg,dgo->no', basis, w.astype(self.dtype))
    base = nn.Dense(self.features, dtype=self.dtype, param_dtype=jnp.float32,
                    kernel_init=dreamer_init(), bias_init=nn.initializers.zeros,
                    name='base')(nn.silu(x.astype(self.dtype)))
    return (base + rbf).reshape(*lead, self.features)


def kan_edge_outputs(params, x, grid_range=KAN_RANGE, grid_size: int = KAN_GRID,
                     order: int = KAN_ORDER, **_) -> jax.Array:
  """phi_oi(x_i) of every edge of a KAN layer, float32 [N, D, O], from its params and inputs
  x [N, D]: w_b silu(x_i) + w_s sum_j c_oij B_j(x_i) (the module docstring; the layer's output
  is their sum over i). The layer's other options do not change phi."""
  x = jnp.asarray(x, jnp.float32)
  coef, w_s = params['spline_coef'], 1.0 / np.sqrt(x.shape[-1])
  if 'spline_scale' in params:
    coef, w_s = coef * params['spline_scale'][..., None], 1.0
  basis = bspline_basis(x, *grid_range, grid_size, order)
  return (jax.nn.silu(x)[..., None] * params['base_weight']
          + w_s * jnp.einsum('nib,iob->nio', basis, coef))


def fastkan_edge_outputs(params, x, grid_range=FASTKAN_RANGE, grid_size: int = FASTKAN_GRID,
                         input_norm: bool = True) -> jax.Array:
  """phi_oi of every edge of a FastKAN layer, float32 [N, D, O], from its params and inputs
  x [N, D]: W_io silu(x_i) + sum_k w_iko exp(-((u_i - mu_k)/h)^2), u = RMSNorm(x) where the
  layer normalises its RBF input (the layer's output is their sum over i plus the base bias)."""
  x = jnp.asarray(x, jnp.float32)
  u = rms_norm(x, params['rbf_norm']['scale'], RMS_EPS, jnp.float32) if input_norm else x
  rbf = jnp.einsum('ndg,dgo->ndo', rbf_basis(u, *grid_range, grid_size), params['rbf_weight'])
  return jax.nn.silu(x)[..., None] * params['base']['kernel'] + rbf


def fastkan_rbf_curves(params, u, grid_range=FASTKAN_RANGE, grid_size: int = FASTKAN_GRID,
                       **_) -> jax.Array:
  """The RBF branch sum_k w_iko exp(-((u - mu_k)/h)^2) of every edge at normalised inputs u
  [G]: float32 [G, D, O]. It is FastKAN's learned univariate function; the base branch adds
  W_io silu(x_i), one linear map of silu for every edge."""
  basis = rbf_basis(jnp.asarray(u, jnp.float32), *grid_range, grid_size)        # [G, K]
  return jnp.einsum('gk,dko->gdo', basis, params['rbf_weight'])


def kan_param_count(d_in: int, d_out: int, grid_size: int = KAN_GRID, order: int = KAN_ORDER,
                    spline_scale: str = 'fixed') -> int:
  """Closed form: spline coefficients + base weights (+ one spline scale per edge)."""
  per_edge = grid_size + order + 1 + (spline_scale == 'per_edge')
  return d_in * d_out * per_edge


def fastkan_param_count(d_in: int, d_out: int, grid_size: int = FASTKAN_GRID,
                        input_norm: bool = True) -> int:
  """Closed form: RBF weights + base Linear (weights and bias) + the RBF branch's norm scale."""
  return d_in * d_out * grid_size + d_in * d_out + d_out + (d_in if input_norm else 0)
