"""FastKAN's RBF branch as fused Pallas kernels: the basis is computed inside the contraction.

    rbf(x)[n, o] = sum_{d, g} exp(-((x[n, d] - mu_g) / h)^2) W[d, g, o]

The plain XLA form (kan.FastKAN) writes the basis [N, D, G] to device memory and reads it back
in the einsum, forward and backward: at the imagination batch (N = 15360 rows, D = 2560,
G = 8) that is 315M values per pass against the 39M of x. Here each program loads a tile of x
once and evaluates the G Gaussians in registers before each matrix product, so the basis never
leaves the chip. Three kernels, tied together by a custom VJP:

- forward: grid over (row tiles, output tiles); loop over D tiles; per centre g a product of
  the [rows, D-tile] basis with W[g, D-tile, out-tile];
- weight gradient: grid over (centre, D tiles, output tiles); loop over row tiles;
  dW[g] += basis_g^T dY;
- input gradient: grid over (row tiles, D tiles); loop over output tiles;
  dx += basis_g' * (dY W[g]^T), with basis_g' = basis_g * -2 (x - mu_g) / h^2.

Basis in float32, cast to the compute dtype for the products (as kan.FastKAN), float32
accumulation. Shapes are padded to the tile sizes (padded weights are zero, so padded inputs
contribute nothing) and the result sliced back. `interpret=True` runs the same kernels on the
CPU (tests); on the GPU they lower through Triton.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

BLOCK_ROWS = 64
BLOCK_IN = 64
BLOCK_OUT = 32


def _pad_to(x, axis: int, multiple: int):
  pad = (-x.shape[axis]) % multiple
  if not pad:
    return x
  widths = [(0, 0)] * x.ndim
  widths[axis] = (0, pad)
  return jnp.pad(x, widths)


def _centres(lo: float, hi: float, grid_size: int):
  return [float(c) for c in np.linspace(lo, hi, grid_size)], (hi - lo) / (grid_size - 1)


def _forward_kernel(x_ref, w_ref, o_ref, *, centres, inv_h, n_in_blocks, dtype):
  acc = jnp.zeros(o_ref.shape, jnp.float32)

  def body(k, acc):
    x = x_ref[:, pl.ds(k * BLOCK_IN, BLOCK_IN)].astype(jnp.float32)
    for g, mu in enumerate(centres):
      z = (x - mu) * inv_h
      basis = jnp.exp(-z * z).astype(dtype)
      w = w_ref[g, pl.ds(k * BLOCK_IN, BLOCK_IN), :].astype(dtype)
      acc = acc + jnp.dot(basis, w, preferred_element_type=jnp.float32)
    return acc

  acc = jax.lax.fori_loop(0, n_in_blocks, body, acc)
  o_ref[...] = acc.astype(o_ref.dtype)


def _weight_grad_kernel(x_ref, dy_ref, dw_ref, *, centres, inv_h, n_row_blocks, dtype):
  g = pl.program_id(0)
  # Centres are static: select this program's with a where-chain (no gather in the kernel).
  mu = sum(jnp.where(g == i, c, 0.0) for i, c in enumerate(centres))
  acc = jnp.zeros(dw_ref.shape[1:], jnp.float32)

  def body(r, acc):
    x = x_ref[pl.ds(r * BLOCK_ROWS, BLOCK_ROWS), :].astype(jnp.float32)
    z = (x - mu) * inv_h
    basis = jnp.exp(-z * z).astype(dtype)
    dy = dy_ref[pl.ds(r * BLOCK_ROWS, BLOCK_ROWS), :].astype(dtype)
    return acc + jnp.dot(basis.T, dy, preferred_element_type=jnp.float32)

  acc = jax.lax.fori_loop(0, n_row_blocks, body, acc)
  dw_ref[0, :, :] = acc


def _input_grad_kernel(x_ref, dy_ref, w_ref, dx_ref, *, centres, inv_h, n_out_blocks, dtype):
  x = x_ref[...].astype(jnp.float32)
  acc = jnp.zeros(x.shape, jnp.float32)

  def body(j, acc):
    dy = dy_ref[:, pl.ds(j * BLOCK_OUT, BLOCK_OUT)].astype(dtype)
    for g, mu in enumerate(centres):
      w = w_ref[g, :, pl.ds(j * BLOCK_OUT, BLOCK_OUT)].astype(dtype)
      t = jnp.dot(dy, w.T, preferred_element_type=jnp.float32)           # [rows, D-tile]
      z = (x - mu) * inv_h
      acc = acc + t * jnp.exp(-z * z) * (-2.0 * inv_h) * z
    return acc

  acc = jax.lax.fori_loop(0, n_out_blocks, body, acc)
  dx_ref[...] = acc.astype(dx_ref.dtype)


def _forward(x, w, lo, hi, dtype, interpret):
  """x [N, D] -> [N, O] for weights w [G, D, O] (centre-major); shapes already padded."""
  n, d = x.shape
  grid_size, _, o = w.shape
  centres, h = _centres(lo, hi, grid_size)
  kernel = functools.partial(_forward_kernel, centres=centres, inv_h=1.0 / h,
                             n_in_blocks=d // BLOCK_IN, dtype=dtype)
  return pl.pallas_call(
      kernel, out_shape=jax.ShapeDtypeStruct((n, o), dtype),
      grid=(n // BLOCK_ROWS, o // BLOCK_OUT),
      in_specs=[pl.BlockSpec((BLOCK_ROWS, d), lambda i, j: (i, 0)),
                pl.BlockSpec((grid_size, d, BLOCK_OUT), lambda i, j: (0, 0, j))],
      out_specs=pl.BlockSpec((BLOCK_ROWS, BLOCK_OUT), lambda i, j: (i, j)),
      interpret=interpret, name='fastkan_rbf_forward')(x, w)


def _weight_grad(x, dy, grid_size, lo, hi, dtype, interpret):
  n, d = x.shape
  o = dy.shape[1]
  centres, h = _centres(lo, hi, grid_size)
  kernel = functools.partial(_weight_grad_kernel, centres=centres, inv_h=1.0 / h,
                             n_row_blocks=n // BLOCK_ROWS, dtype=dtype)
  return pl.pallas_call(
      kernel, out_shape=jax.ShapeDtypeStruct((grid_size, d, o), jnp.float32),
      grid=(grid_size, d // BLOCK_IN, o // BLOCK_OUT),
      in_specs=[pl.BlockSpec((n, BLOCK_IN), lambda g, i, j: (0, i)),
                pl.BlockSpec((n, BLOCK_OUT), lambda g, i, j: (0, j))],
      out_specs=pl.BlockSpec((1, BLOCK_IN, BLOCK_OUT), lambda g, i, j: (g, i, j)),
      interpret=interpret, name='fastkan_rbf_weight_grad')(x, dy)


def _input_grad(x, dy, w, lo, hi, dtype, interpret):
  n, d = x.shape
  grid_size, _, o = w.shape
  centres, h = _centres(lo, hi, grid_size)
  kernel = functools.partial(_input_grad_kernel, centres=centres, inv_h=1.0 / h,
                             n_out_blocks=o // BLOCK_OUT, dtype=dtype)
  return pl.pallas_call(
      kernel, out_shape=jax.ShapeDtypeStruct((n, d), jnp.float32),
      grid=(n // BLOCK_ROWS, d // BLOCK_IN),
      in_specs=[pl.BlockSpec((BLOCK_ROWS, BLOCK_IN), lambda i, k: (i, k)),
                pl.BlockSpec((BLOCK_ROWS, o), lambda i, k: (i, 0)),
                pl.BlockSpec((grid_size, BLOCK_IN, o), lambda i, k: (0, k, 0))],
      out_specs=pl.BlockSpec((BLOCK_ROWS, BLOCK_IN), lambda i, k: (i, k)),
      interpret=interpret, name='fastkan_rbf_input_grad')(x, dy, w)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def _rbf_padded(x, w, lo, hi, dtype, interpret):
  return _forward(x, w, lo, hi, dtype, interpret)


def _rbf_fwd(x, w, lo, hi, dtype, interpret):
  return _forward(x, w, lo, hi, dtype, interpret), (x, w)


def _rbf_bwd(lo, hi, dtype, interpret, res, dy):
  x, w = res
  dw = _weight_grad(x, dy, w.shape[0], lo, hi, dtype, interpret)
  dx = _input_grad(x, dy, w, lo, hi, dtype, interpret)
  return dx.astype(x.dtype), dw.astype(w.dtype)


_rbf_padded.defvjp(_rbf_fwd, _rbf_bwd)


def rbf_contract(x, weight, lo: float, hi: float, dtype=jnp.bfloat16, interpret: bool = False):
  """sum_{d, g} rbf_basis(x, lo, hi, G)[n, d, g] weight[d, g, o] for x [N, D] and weight
  [D, G, O] (kan.FastKAN's layout), fused; returns [N, O] in `dtype`. Differentiable in x
  and weight."""
  if x.ndim != 2 or weight.ndim != 3 or weight.shape[0] != x.shape[1]:
    raise ValueError(f'rbf_contract: x [N, D] and weight [D, G, O] expected, got {x.shape} '
                     f'and {weight.shape}')
  n, d = x.shape
  o = weight.shape[2]
  w = jnp.transpose(weight, (1, 0, 2))                                  # [G, D, O]
  xp = _pad_to(_pad_to(x, 0, BLOCK_ROWS), 1, BLOCK_IN)
  wp = _pad_to(_pad_to(w, 1, BLOCK_IN), 2, BLOCK_OUT)
  return _rbf_padded(xp, wp, float(lo), float(hi), dtype, interpret)[:n, :o]
