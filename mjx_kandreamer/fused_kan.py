"""KAN and FastKAN edge sums as fused Pallas kernels: the basis is computed inside the contraction.

    y[n, o] = sum_{d, j} B_j(x[n, d]) W[j, d, o]

with B_j the Gaussian RBFs of FastKAN (exp(-((x - mu_j) / h)^2), j < G) or the uniform cubic
B-splines of KAN (j < G + 3, input clamped to the grid). The plain XLA form (kan.py) writes the
basis [N, D, J] to device memory and reads it back in the einsum, forward and backward: at the
imagination batch (N = 15360 rows, D = 2560, J = 8 or 11) that is 315M-433M values per pass
against the 39M of x. Here each program loads a tile of x once and evaluates the J basis
functions in registers before each matrix product, so the basis never leaves the chip. Three
kernels, tied together by a custom VJP:

- forward: grid over (row tiles, output tiles); loop over D tiles; per basis index j a product
  of the [rows, D-tile] basis with W[j, D-tile, out-tile];
- weight gradient: grid over (j, D tiles, output tiles); loop over row tiles;
  dW[j] += B_j(x)^T dY;
- input gradient: grid over (row tiles, D tiles); loop over output tiles;
  dx += B_j'(x) * (dY W[j]^T).

Both bases are affine in j (centre mu_j = lo + j h; spline B_j(x) = N3((x - t_0) / h - j), the
cardinal cubic B-spline N3 on [0, 4]), so a kernel evaluates any j from a program index. The
basis is float32, cast to the compute dtype for the products (as kan.py), with float32
accumulation. Shapes are padded to the tile sizes (padded weights are zero, so padded inputs
contribute nothing) and the result sliced back. `interpret=True` runs the same kernels on the
CPU (tests); on the GPU they lower through Triton.

`impl='xla'` is the same sum without Pallas: J products of the [N, D] basis slice B_j(x) with
W[j], each basis slice an elementwise function of x, and a custom VJP that recomputes the
slices in the backward pass instead of saving them. Whether the basis then stays off memory
is up to XLA: its GPU matmul fusion can take elementwise producers of an operand into the
matmul kernel. Plain autodiff of the same form would save all J slices for the backward.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

# Tile sizes (rows, inputs, outputs); outputs None: every output in one tile (the basis tile
# is then evaluated once per row and input tile). Powers of two (Triton). 64/64/32 is the
# version measured in BENCHMARKS.md; benchmarks/fused_kan.py --tiles compares others.
DEFAULT_TILES = (64, 64, None)


def _pad_to(x, axis: int, multiple: int):
  pad = (-x.shape[axis]) % multiple
  if not pad:
    return x
  widths = [(0, 0)] * x.ndim
  widths[axis] = (0, pad)
  return jnp.pad(x, widths)


@dataclasses.dataclass(frozen=True)
class Basis:
  """J univariate functions of x, each given with its derivative; hashable (a static argument)."""
  kind: str          # 'rbf' | 'bspline3'
  count: int         # J
  lo: float
  hi: float
  spacing: float     # h: centre spacing (rbf) or knot spacing (bspline3)

  def value_and_grad(self, x, j):
    """(B_j(x), B_j'(x)) in float32 for x float32 and j an int (static or traced)."""
    if self.kind == 'rbf':
      inv_h = 1.0 / self.spacing
      z = (x - (self.lo + j * self.spacing)) * inv_h
      value = jnp.exp(-z * z)
      return value, value * (-2.0 * inv_h) * z
    inside = (x > self.lo) & (x < self.hi)
    s = (jnp.clip(x, self.lo, self.hi) - (self.lo - 3 * self.spacing)) / self.spacing - j
    value, slope = _cubic_bspline(s)
    return value, jnp.where(inside, slope / self.spacing, 0.0)


def _cubic_bspline(s):
  """The cardinal cubic B-spline N3 on [0, 4] and its derivative."""
  s2, s3 = s * s, s * s * s
  r = 4.0 - s
  pieces = [
      (s < 1.0, s3 / 6.0, s2 / 2.0),
      (s < 2.0, (-3.0 * s3 + 12.0 * s2 - 12.0 * s + 4.0) / 6.0, (-3.0 * s2 + 8.0 * s - 4.0) / 2.0),
      (s < 3.0, (3.0 * s3 - 24.0 * s2 + 60.0 * s - 44.0) / 6.0, (3.0 * s2 - 16.0 * s + 20.0) / 2.0),
      (s <= 4.0, r * r * r / 6.0, -r * r / 2.0),
  ]
  value = jnp.zeros_like(s)
  slope = jnp.zeros_like(s)
  for cond, v, d in reversed(pieces):
    value = jnp.where(cond, v, value)
    slope = jnp.where(cond, d, slope)
  outside = (s < 0.0) | (s > 4.0)
  return jnp.where(outside, 0.0, value), jnp.where(outside, 0.0, slope)


def rbf_basis_spec(lo: float, hi: float, grid_size: int) -> Basis:
  return Basis('rbf', grid_size, float(lo), float(hi), (hi - lo) / (grid_size - 1))


def bspline_basis_spec(lo: float, hi: float, grid_size: int, order: int = 3) -> Basis:
  if order != 3:
    raise ValueError(f'the fused KAN kernels implement cubic B-splines (order 3), got {order}')
  return Basis('bspline3', grid_size + order, float(lo), float(hi), (hi - lo) / grid_size)


def _forward_kernel(x_ref, w_ref, o_ref, *, basis, n_in_blocks, dtype, tiles):
  _, tile_in, _ = tiles
  acc = jnp.zeros(o_ref.shape, jnp.float32)

  def body(k, acc):
    x = x_ref[:, pl.ds(k * tile_in, tile_in)].astype(jnp.float32)
    for j in range(basis.count):
      b, _ = basis.value_and_grad(x, j)
      w = w_ref[j, pl.ds(k * tile_in, tile_in), :].astype(dtype)
      acc = acc + jnp.dot(b.astype(dtype), w, preferred_element_type=jnp.float32)
    return acc

  acc = jax.lax.fori_loop(0, n_in_blocks, body, acc)
  o_ref[...] = acc.astype(o_ref.dtype)


def _weight_grad_kernel(x_ref, dy_ref, dw_ref, *, basis, n_row_blocks, dtype, tiles):
  tile_rows, _, _ = tiles
  j = pl.program_id(0).astype(jnp.float32)
  acc = jnp.zeros(dw_ref.shape[1:], jnp.float32)

  def body(r, acc):
    x = x_ref[pl.ds(r * tile_rows, tile_rows), :].astype(jnp.float32)
    b, _ = basis.value_and_grad(x, j)
    dy = dy_ref[pl.ds(r * tile_rows, tile_rows), :].astype(dtype)
    return acc + jnp.dot(b.astype(dtype).T, dy, preferred_element_type=jnp.float32)

  acc = jax.lax.fori_loop(0, n_row_blocks, body, acc)
  dw_ref[0, :, :] = acc


def _input_grad_kernel(x_ref, dy_ref, w_ref, dx_ref, *, basis, n_out_blocks, dtype, tiles):
  _, _, tile_out = tiles
  x = x_ref[...].astype(jnp.float32)
  acc = jnp.zeros(x.shape, jnp.float32)

  def body(i, acc):
    dy = dy_ref[:, pl.ds(i * tile_out, tile_out)].astype(dtype)
    for j in range(basis.count):
      w = w_ref[j, :, pl.ds(i * tile_out, tile_out)].astype(dtype)
      t = jnp.dot(dy, w.T, preferred_element_type=jnp.float32)           # [rows, D-tile]
      _, slope = basis.value_and_grad(x, j)
      acc = acc + t * slope
    return acc

  acc = jax.lax.fori_loop(0, n_out_blocks, body, acc)
  dx_ref[...] = acc.astype(dx_ref.dtype)


def _forward(x, w, basis, dtype, interpret, tiles):
  """x [N, D] -> [N, O] for weights w [J, D, O] (basis-major); shapes already padded."""
  tile_rows, tile_in, tile_out = tiles
  n, d = x.shape
  count, _, o = w.shape
  kernel = functools.partial(_forward_kernel, basis=basis, n_in_blocks=d // tile_in, dtype=dtype,
                             tiles=tiles)
  return pl.pallas_call(
      kernel, out_shape=jax.ShapeDtypeStruct((n, o), dtype),
      grid=(n // tile_rows, o // tile_out),
      in_specs=[pl.BlockSpec((tile_rows, d), lambda i, j: (i, 0)),
                pl.BlockSpec((count, d, tile_out), lambda i, j: (0, 0, j))],
      out_specs=pl.BlockSpec((tile_rows, tile_out), lambda i, j: (i, j)),
      interpret=interpret, name=f'{basis.kind}_forward')(x, w)


def _weight_grad(x, dy, basis, dtype, interpret, tiles):
  tile_rows, tile_in, tile_out = tiles
  n, d = x.shape
  o = dy.shape[1]
  kernel = functools.partial(_weight_grad_kernel, basis=basis, n_row_blocks=n // tile_rows,
                             dtype=dtype, tiles=tiles)
  return pl.pallas_call(
      kernel, out_shape=jax.ShapeDtypeStruct((basis.count, d, o), jnp.float32),
      grid=(basis.count, d // tile_in, o // tile_out),
      in_specs=[pl.BlockSpec((n, tile_in), lambda g, i, j: (0, i)),
                pl.BlockSpec((n, tile_out), lambda g, i, j: (0, j))],
      out_specs=pl.BlockSpec((1, tile_in, tile_out), lambda g, i, j: (g, i, j)),
      interpret=interpret, name=f'{basis.kind}_weight_grad')(x, dy)


def _input_grad(x, dy, w, basis, dtype, interpret, tiles):
  tile_rows, tile_in, tile_out = tiles
  n, d = x.shape
  count, _, o = w.shape
  kernel = functools.partial(_input_grad_kernel, basis=basis, n_out_blocks=o // tile_out,
                             dtype=dtype, tiles=tiles)
  return pl.pallas_call(
      kernel, out_shape=jax.ShapeDtypeStruct((n, d), jnp.float32),
      grid=(n // tile_rows, d // tile_in),
      in_specs=[pl.BlockSpec((tile_rows, tile_in), lambda i, k: (i, k)),
                pl.BlockSpec((tile_rows, o), lambda i, k: (i, 0)),
                pl.BlockSpec((count, tile_in, o), lambda i, k: (0, k, 0))],
      out_specs=pl.BlockSpec((tile_rows, tile_in), lambda i, k: (i, k)),
      interpret=interpret, name=f'{basis.kind}_input_grad')(x, dy, w)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def _contract_padded(x, w, basis, dtype, interpret, tiles):
  return _forward(x, w, basis, dtype, interpret, tiles)


def _contract_fwd(x, w, basis, dtype, interpret, tiles):
  return _forward(x, w, basis, dtype, interpret, tiles), (x, w)


def _contract_bwd(basis, dtype, interpret, tiles, res, dy):
  x, w = res
  dw = _weight_grad(x, dy, basis, dtype, interpret, tiles)
  dx = _input_grad(x, dy, w, basis, dtype, interpret, tiles)
  return dx.astype(x.dtype), dw.astype(w.dtype)


_contract_padded.defvjp(_contract_fwd, _contract_bwd)


def _per_basis_forward(x, w, basis, dtype):
  x32 = x.astype(jnp.float32)
  y = jnp.zeros((x.shape[0], w.shape[2]), jnp.float32)
  for j in range(basis.count):
    b, _ = basis.value_and_grad(x32, j)
    y = y + jnp.dot(b.astype(dtype), w[j].astype(dtype), preferred_element_type=jnp.float32)
  return y.astype(dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _per_basis(x, w, basis, dtype):
  return _per_basis_forward(x, w, basis, dtype)


def _per_basis_fwd(x, w, basis, dtype):
  return _per_basis_forward(x, w, basis, dtype), (x, w)


def _per_basis_bwd(basis, dtype, res, dy):
  x, w = res
  x32, dy_c = x.astype(jnp.float32), dy.astype(dtype)
  dx = jnp.zeros(x.shape, jnp.float32)
  dws = []
  for j in range(basis.count):
    b, slope = basis.value_and_grad(x32, j)
    dws.append(jnp.dot(b.astype(dtype).T, dy_c, preferred_element_type=jnp.float32))
    dx = dx + slope * jnp.dot(dy_c, w[j].astype(dtype).T, preferred_element_type=dtype)
  return dx.astype(x.dtype), jnp.stack(dws).astype(w.dtype)


_per_basis.defvjp(_per_basis_fwd, _per_basis_bwd)

IMPLS = ('pallas', 'xla')


def _resolve_tiles(tiles, outputs: int):
  rows, inputs, outs = tiles
  if outs is None:
    outs = max(16, 1 << (outputs - 1).bit_length())
  for t in (rows, inputs, outs):
    if t < 16 or t & (t - 1):
      raise ValueError(f'fused_kan: tile sizes must be powers of two >= 16, got {tiles}')
  return rows, inputs, outs


def contract(x, weight, basis: Basis, dtype=jnp.bfloat16, interpret: bool = False,
             tiles=DEFAULT_TILES, impl: str = 'pallas'):
  """sum_{d, j} B_j(x[n, d]) weight[j, d, o] for x [N, D], weight [J, D, O]; returns [N, O]
  in `dtype`, differentiable in x and weight. `tiles`: (rows, inputs, outputs or None), for
  impl 'pallas'; impl 'xla': J matmuls left to XLA (module docstring)."""
  if x.ndim != 2 or weight.ndim != 3 or weight.shape[1] != x.shape[1] \
      or weight.shape[0] != basis.count:
    raise ValueError(f'fused_kan.contract: x [N, D] and weight [{basis.count}, D, O] expected, '
                     f'got {x.shape} and {weight.shape}')
  if impl not in IMPLS:
    raise ValueError(f'fused_kan.contract: impl must be one of {IMPLS}, got {impl!r}')
  if impl == 'xla':
    return _per_basis(x, weight, basis, dtype)
  n, o = x.shape[0], weight.shape[2]
  tiles = _resolve_tiles(tuple(tiles), o)
  xp = _pad_to(_pad_to(x, 0, tiles[0]), 1, tiles[1])
  wp = _pad_to(_pad_to(weight, 1, tiles[1]), 2, tiles[2])
  return _contract_padded(xp, wp, basis, dtype, interpret, tiles)[:n, :o]


def rbf_contract(x, weight, lo: float, hi: float, dtype=jnp.bfloat16, interpret: bool = False,
                 tiles=DEFAULT_TILES, impl: str = 'pallas'):
  """FastKAN's RBF branch: einsum('ndg,dgo->no', kan.rbf_basis(x, lo, hi, G), weight) for
  weight [D, G, O] (kan.FastKAN's layout), fused."""
  if weight.ndim != 3:
    raise ValueError(f'rbf_contract: weight [D, G, O] expected, got {weight.shape}')
  basis = rbf_basis_spec(lo, hi, weight.shape[1])
  return contract(x, jnp.transpose(weight, (1, 0, 2)), basis, dtype, interpret, tiles, impl)


def bspline_contract(x, coef, lo: float, hi: float, grid_size: int, order: int = 3,
                     dtype=jnp.bfloat16, interpret: bool = False, tiles=DEFAULT_TILES,
                     impl: str = 'pallas'):
  """KAN's spline branch: einsum('nib,iob->no', kan.bspline_basis(x, ...), coef) for coef
  [D, O, G + order] (kan.KAN's layout), fused."""
  basis = bspline_basis_spec(lo, hi, grid_size, order)
  if coef.ndim != 3 or coef.shape[2] != basis.count:
    raise ValueError(f'bspline_contract: coef [D, O, {basis.count}] expected, got {coef.shape}')
  return contract(x, jnp.transpose(coef, (2, 0, 1)), basis, dtype, interpret, tiles, impl)
