"""The posterior step (rssm_fused.forward_step) as five Pallas kernels.

XLA runs a posterior step as ~29 GPU kernels (BENCHMARKS.md, "Kernels per posterior step"):
each 16-row matrix product split along K into two, each RMSNorm two more, transposes of the
gate values, the sample. Here a step is five kernels, one per place where a program needs a
value that other programs compute (a full row for a norm, all latents for the next input):

1. `features`: the deter and stoch input layers' norms and SiLU, from the products cached by
   the previous step (a single program; [R, H] in, [R, H] out);
2. `core_hidden`: the block-diagonal hidden layer, one program per (group, column tile), with
   each tile's sum of squares for the core norm;
3. `gates`: the core norm from those sums, the block-diagonal gates and the GRU update, one
   program per (group, column tile): h' tile by tile;
4. `post_in`: h' [W_post | W_in] (the posterior layer's h' rows and the next step's deter input
   layer in one product), split along columns and K; partial products out;
5. `post_head`: the posterior layer's norm, its logits, the unimix sample, and each program's
   share of z' W_stoch for the next step, one program per group of latents.

The carry between steps is (state, the partial products of kernel 4, the partial z' W_stoch of
kernel 5): the next step's input layers start from them, so neither product is recomputed.
Matrix operands are in the compute dtype and accumulate in float32, as in forward_step; the
sums of partial products are added in float32 before any rounding. On the CPU the kernels run
in Pallas' interpret mode (slow; for tests), chosen per lowering platform with
`lax.platform_dependent`; on a GPU they are Triton kernels.

Triton's blocks need power-of-two sides of at least 16 for matrix products: deter / blocks,
hidden and classes must be such (the paper's 256, 256, 16 are); rows are padded to 16.
The backward recurrence is six kernels more (`_backward`, rssm_fused.backward_step's
arithmetic): 11 kernels per posterior step, forward and backward, against XLA's ~49.

Measured on an H100 (BENCHMARKS.md, session 10): the scan alone takes 15.9 ms here against
6.2 ms for the same arithmetic as XLA array code ("manual"), ~22 us per kernel. Few launches
are not enough; the kernels themselves are slow (K loops without pipelining at num_stages = 1,
kernels of 1-8 programs). Not the default; the options below are there to tune it.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from mjx_kandreamer import dists, mixed
from mjx_kandreamer import rssm as rssm_lib
from mjx_kandreamer import rssm_fused
from mjx_kandreamer.kan import RMS_EPS

_norm_silu = rssm_fused._norm_silu
_norm_silu_bwd = rssm_fused._norm_silu_bwd


class Options(NamedTuple):
  """Tile sizes; None takes the default below, shrunk to fit a small model."""
  core_tile: int | None = None           # 32: columns per core_hidden / gates program
  post_tile: int | None = None           # 64: columns per post_in program
  post_k_split: int | None = None        # 4: K slices of post_in (partial products summed by the readers)
  latents_per_program: int | None = None  # 4: post_head and head_bwd
  bwd_tile: int | None = None            # 64: columns per post_bwd / hidden_x_bwd / inputs_bwd program
  k_chunk: int | None = None             # 64: K per product in the kernels that loop over K (registers)
  num_warps: int = 4
  num_stages: int = 1                    # Triton's software pipelining of the K loops' loads


DEFAULTS = dict(core_tile=32, post_tile=64, post_k_split=4, latents_per_program=4, bwd_tile=64,
                k_chunk=64)


def resolve(dims: rssm_fused.Dims, options: Options) -> Options:
  """The options with each None replaced by its default, halved until it fits the sizes."""
  d, h, s, c, g = dims.deter, dims.hidden, dims.stoch, dims.classes, dims.blocks
  fits = dict(core_tile=lambda v: (d // g) % v == 0, post_tile=lambda v: (2 * h) % v == 0,
              post_k_split=lambda v: d % v == 0 and d // v >= 16,
              latents_per_program=lambda v: s % v == 0,
              bwd_tile=lambda v: math.gcd(d, 2 * h, s * c) % v == 0,
              k_chunk=lambda v: (d // g) % v == 0 and (d // out['post_k_split']) % v == 0)
  out = options._asdict()
  for name, default in DEFAULTS.items():      # in order: k_chunk's fit reads post_k_split
    if out[name] is None:
      v = default
      while v > 1 and not fits[name](v):
        v //= 2
      out[name] = v
  return Options(**out)


class KernelWeights(NamedTuple):
  w: rssm_fused.StepWeights
  w_hh: jax.Array     # [G, D/G, D/G]  core hidden layer, rows of the group's h slice
  w_hd: jax.Array     # [G, H, D/G]    rows of the deter features
  w_hs: jax.Array     # [G, H, D/G]    rows of the stoch features
  w_ha: jax.Array     # [G, H, D/G]    rows of the action features
  w_pin: jax.Array    # [D, 2H]        [W_post (h' rows) | W_in]
  w_x: jax.Array      # [2H, D]        the hidden layer's deter and stoch feature rows, with
                      #                all groups side by side: the backward's x cotangent is
                      #                one product over D


class KernelResiduals(NamedTuple):
  """What a kernel step keeps for its backward (rows padded to R; float32)."""
  keep: jax.Array     # [R]
  h_in: jax.Array     # [R, D]
  a_in: jax.Array     # [R, H]
  a_st: jax.Array     # [R, H]
  u: jax.Array        # [R, D]
  ssq: jax.Array      # [G * D/G/core_tile, R] the core norm's partial sums of squares
  g_r: jax.Array      # [R, D]   gate pre-activations, flat over (group, unit)
  g_c: jax.Array
  g_u: jax.Array
  p: jax.Array        # [R, H]
  logits: jax.Array   # [R, S*C]


class Carry(NamedTuple):
  state: rssm_lib.RSSMState     # rows padded to R
  deter_parts: jax.Array        # [KS, R, 2H]  partial h [W_post | W_in]; the W_in half is used
  stoch_parts: jax.Array        # [NP, R, H]   partial z W_stoch


def _pow2(n):
  return n >= 16 and not n & (n - 1)


def check_dims(dims: rssm_fused.Dims, options: Options):
  """ValueError naming the config key for sizes the Triton kernels cannot block."""
  d, h, c, s, g = dims.deter, dims.hidden, dims.classes, dims.stoch, dims.blocks
  for key, value in (('model.deter / model.blocks', d // g), ('model.hidden', h),
                     ('model.classes', c)):
    if not _pow2(value):
      raise ValueError(f"train.observe_impl 'pallas' needs {key} to be a power of two >= 16 "
                       f'(a Triton block side); it is {value}')
  o = options
  for name, value, whole in (('core_tile', o.core_tile, d // g), ('post_tile', o.post_tile, 2 * h),
                             ('latents_per_program', o.latents_per_program, s),
                             ('bwd_tile', o.bwd_tile, math.gcd(d, 2 * h, s * c))):
    if value < 1 or value & (value - 1) or whole % value:
      raise ValueError(f'rssm_pallas option {name} must be a power of two dividing {whole}, '
                       f'got {value}')
  if o.post_k_split < 1 or o.post_k_split & (o.post_k_split - 1) or d % o.post_k_split:
    raise ValueError(f'rssm_pallas option post_k_split must be a power of two dividing '
                     f'model.deter ({d}), got {o.post_k_split}')
  if o.k_chunk < 16 or o.k_chunk & (o.k_chunk - 1) or (d // g) % o.k_chunk or (d // o.post_k_split) % o.k_chunk:
    raise ValueError(f'rssm_pallas option k_chunk must be a power of two >= 16 dividing '
                     f'model.deter / model.blocks and model.deter / post_k_split, got {o.k_chunk}')
  if o.num_warps not in (1, 2, 4, 8, 16) or o.num_stages < 1:
    raise ValueError(f'rssm_pallas options: num_warps must be 1, 2, 4, 8 or 16 and num_stages '
                     f'>= 1, got {o.num_warps} and {o.num_stages}')
  if min(o.core_tile, o.post_tile, o.bwd_tile) < 16:
    raise ValueError('rssm_pallas options core_tile, post_tile and bwd_tile must be >= 16 '
                     '(Triton blocks)')
  if h % (s // o.latents_per_program):
    raise ValueError(f'rssm_pallas: model.hidden ({h}) must divide into model.stoch / '
                     f'latents_per_program = {s // o.latents_per_program} programs')


def step_impl(dims: rssm_fused.Dims, **options) -> rssm_fused.StepImpl:
  unknown = set(options) - set(Options._fields)
  if unknown:
    raise ValueError(f'rssm_pallas: unknown options {sorted(unknown)}; known: {Options._fields}')
  opts = resolve(dims, Options(**options))
  check_dims(dims, opts)
  return rssm_fused.StepImpl(functools.partial(_prepare, opts), functools.partial(_init, opts),
                             functools.partial(_forward, opts), functools.partial(_backward, opts))


def to_residuals(res: KernelResiduals, dims, rows: int) -> rssm_fused.Residuals:
  """The kernels' residuals in forward_step's form (for comparing the two)."""
  g = dims.blocks
  cut = lambda x: x[:rows]
  gates = jnp.concatenate([x.reshape(x.shape[0], g, -1) for x in (res.g_r, res.g_c, res.g_u)], -1)
  logits = res.logits.reshape(-1, dims.stoch, dims.classes)
  return rssm_fused.Residuals(cut(res.keep)[:, None], cut(res.h_in), cut(res.a_in),
                              cut(res.a_st), cut(res.u), cut(gates), cut(res.p), cut(logits))


# ------------------------------------------------------------------ outside the scan

def _prepare(opts, w: rssm_fused.StepWeights, dims) -> KernelWeights:
  d, h, g = dims.deter, dims.hidden, dims.blocks
  dg = d // g
  w_h = w.w_h
  w_x = jnp.transpose(w_h[:, dg:dg + 2 * h], (1, 0, 2)).reshape(2 * h, d)
  return KernelWeights(w, w_h[:, :dg], w_h[:, dg:dg + h], w_h[:, dg + h:dg + 2 * h],
                       w_h[:, dg + 2 * h:], jnp.concatenate([w.w_p, w.w_in], 1), w_x)


def _rows(b):
  return max(16, -(-b // 16) * 16)


def _pad(x, r):
  return x if x.shape[0] == r else jnp.pad(x, [(0, r - x.shape[0])] + [(0, 0)] * (x.ndim - 1))


def _init(opts, kw: KernelWeights, dims, state: rssm_lib.RSSMState) -> Carry:
  r, h = _rows(state.deter.shape[0]), dims.hidden
  ks, np_ = opts.post_k_split, dims.stoch // opts.latents_per_program
  deter = _pad(state.deter.astype(jnp.float32), r)
  stoch = _pad(state.stoch.astype(jnp.float32), r)
  deter_in = mixed.matmul(deter, kw.w.w_in, dims.dtype)
  stoch_in = mixed.matmul(stoch.reshape(r, -1), kw.w.w_s, dims.dtype)
  deter_parts = jnp.zeros((ks, r, 2 * h), jnp.float32).at[0, :, h:].set(deter_in)
  stoch_parts = jnp.zeros((np_, r, h), jnp.float32).at[0].set(stoch_in)
  return Carry(rssm_lib.RSSMState(deter, stoch), deter_parts, stoch_parts)


# ------------------------------------------------------------------ kernels

def _dot_over_k(k_total, chunk, operands, out_shape, trans_b=False):
  """sum_k dot(a_k, b_k) over K in chunks: `operands(ds)` gives (a, b) for the K slice ds.
  Loading all of K at once spills registers (gpu_hlo.py --ptxas), so loop over it."""
  def body(k, acc):
    a, b = operands(pl.ds(pl.multiple_of(k * chunk, chunk), chunk))
    return acc + pl_triton.dot(a, b, trans_b=trans_b)
  return jax.lax.fori_loop(0, k_total // chunk, body, jnp.zeros(out_shape, jnp.float32))


def _core_inv_rms(dims, ssq_ref):
  """[R, 1] 1 / rms of the core hidden row, from core_hidden's per-tile sums of squares."""
  return jax.lax.rsqrt(jnp.sum(ssq_ref[...], axis=0) / dims.deter + RMS_EPS)[:, None]


def _features_kernel(dims, keep_ref, dparts_ref, sparts_ref, b_in_ref, s_in_ref, b_s_ref,
                     s_s_ref, df_ref, sf_ref, a_in_ref, a_st_ref):
  h = dims.hidden
  keep = keep_ref[...][:, None]
  a_in = keep * jnp.sum(dparts_ref[:, :, pl.ds(h, h)], axis=0) + b_in_ref[...][None, :]
  a_st = keep * jnp.sum(sparts_ref[...], axis=0) + b_s_ref[...][None, :]
  a_in_ref[...] = a_in
  a_st_ref[...] = a_st
  df_ref[...] = _norm_silu(a_in, s_in_ref[...][None, :]).astype(df_ref.dtype)
  sf_ref[...] = _norm_silu(a_st, s_s_ref[...][None, :]).astype(sf_ref.dtype)


def _core_hidden_kernel(dims, tile, deter_ref, keep_ref, df_ref, sf_ref, af_ref, w_hh_ref,
                        w_hd_ref, w_hs_ref, w_ha_ref, b_h_ref, u_ref, ssq_ref, h_in_ref):
  dt = dims.dtype
  j = pl.program_id(1)
  keep = keep_ref[...][:, None]
  h_in = deter_ref[...] * keep                                   # [R, D/G], the group's slice
  u = pl_triton.dot(h_in.astype(dt), w_hh_ref[...])
  u += pl_triton.dot(df_ref[...], w_hd_ref[...])
  u += pl_triton.dot(sf_ref[...], w_hs_ref[...])
  u += pl_triton.dot(af_ref[...].astype(dt), w_ha_ref[...])
  u += b_h_ref[...][None, :]
  u_ref[...] = u
  ssq_ref[...] = jnp.sum(u * u, axis=1)
  h_in_ref[...] = deter_ref[:, pl.ds(j * tile, tile)] * keep


def _gates_kernel(dims, chunk, u_ref, ssq_ref, s_c_ref, w_r_ref, w_c_ref, w_u_ref, b_r_ref,
                  b_c_ref, b_u_ref, h_in_ref, h_new_ref, g_r_ref, g_c_ref, g_u_ref):
  dt = dims.dtype
  r, tile = h_new_ref.shape
  rr = _core_inv_rms(dims, ssq_ref)

  def body(k, acc):
    ds = pl.ds(pl.multiple_of(k * chunk, chunk), chunk)
    n = u_ref[:, ds] * rr * s_c_ref[ds][None, :]
    v = (n * jax.nn.sigmoid(n)).astype(dt)
    return tuple(a + pl_triton.dot(v, w[ds, :]) for a, w in zip(acc, (w_r_ref, w_c_ref, w_u_ref)))
  zero = jnp.zeros((r, tile), jnp.float32)
  g_r, g_c, g_u = jax.lax.fori_loop(0, u_ref.shape[1] // chunk, body, (zero, zero, zero))
  g_r += b_r_ref[...][None, :]
  g_c += b_c_ref[...][None, :]
  g_u += b_u_ref[...][None, :]
  g_r_ref[...], g_c_ref[...], g_u_ref[...] = g_r, g_c, g_u
  reset = jax.nn.sigmoid(g_r)
  cand = jnp.tanh(reset * g_c)
  update = jax.nn.sigmoid(g_u - 1.0)
  h_new_ref[...] = update * cand + (1.0 - update) * h_in_ref[...]


def _post_in_kernel(dims, chunk, h_ref, w_ref, out_ref):
  out_ref[...] = _dot_over_k(h_ref.shape[1], chunk,
                             lambda ds: (h_ref[:, ds].astype(dims.dtype), w_ref[ds, :]),
                             out_ref.shape)


def _post_head_kernel(dims, lpp, dparts_ref, e_ref, s_p_ref, w_o_ref, b_o_ref, gumbel_ref,
                      w_s_ref, logits_ref, z_ref, sparts_ref, p_ref):
  c, dt = dims.classes, dims.dtype
  i = pl.program_id(0)
  p = jnp.sum(dparts_ref[...], axis=0) + e_ref[...]                     # [R, H]
  pf = _norm_silu(p, s_p_ref[...][None, :]).astype(dt)
  part = None
  for l in range(lpp):                           # the program's latents, unrolled
    cols = pl.ds(l * c, c)
    logits = pl_triton.dot(pf, w_o_ref[:, cols]) + b_o_ref[cols][None, :]     # [R, C]
    z = dists.straight_through_from_noise(gumbel_ref[:, cols],
                                          dists.unimix_probs(logits, dims.unimix))
    logits_ref[:, cols] = logits
    z_ref[:, cols] = z
    term = pl_triton.dot(z.astype(dt), w_s_ref[cols, :])
    part = term if part is None else part + term
  sparts_ref[...] = part
  hp = p_ref.shape[1]
  p_ref[...] = (jnp.sum(dparts_ref[:, :, pl.ds(i * hp, hp)], axis=0)
                + e_ref[:, pl.ds(i * hp, hp)])


# ------------------------------------------------------------------ one step

def _call(kernel, name, grid, in_specs, out_specs, out_shape, launch, *args):
  """pallas_call on a GPU (Triton; launch = (num_warps, num_stages)), interpret mode elsewhere."""
  def call(interpret):
    extra = {} if interpret else {'compiler_params': _triton_params(*launch)}
    return pl.pallas_call(kernel, out_shape=out_shape, grid=grid, in_specs=in_specs,
                          out_specs=out_specs, interpret=interpret, name=name, **extra)(*args)
  return jax.lax.platform_dependent(cuda=lambda: call(False), default=lambda: call(True))


def _triton_params(num_warps: int, num_stages: int):
  return pl_triton.CompilerParams(num_warps=num_warps, num_stages=num_stages)


def _forward(opts: Options, kw: KernelWeights, dims, carry: Carry, keep, action_feat,
             embed_proj, gumbel):
  """rssm_fused.forward_step's contract, with the Carry above."""
  b = keep.shape[0]
  d, h, s, c, g, dt = dims.deter, dims.hidden, dims.stoch, dims.classes, dims.blocks, dims.dtype
  r = carry.state.deter.shape[0]
  dg, tile = d // g, opts.core_tile
  nt = dg // tile
  ks, tp = opts.post_k_split, opts.post_tile
  lpp = opts.latents_per_program
  np_ = s // lpp
  lc = lpp * c
  w = kw.w
  f32 = jnp.float32
  launch = (opts.num_warps, opts.num_stages)
  keep_r = _pad(keep[:, 0].astype(f32), r)
  action_feat = _pad(action_feat.astype(dt), r)
  embed_proj = _pad(embed_proj.astype(f32), r)
  gumbel = _pad(gumbel.reshape(b, s * c).astype(f32), r)
  full = lambda shape: pl.BlockSpec(shape, lambda *_: (0,) * len(shape))
  sds = jax.ShapeDtypeStruct

  df, sf, a_in, a_st = _call(
      functools.partial(_features_kernel, dims), 'rssm_features', (1,),
      [full((r,)), full((ks, r, 2 * h)), full((np_, r, h))] + [full((h,))] * 4,
      [full((r, h))] * 4, [sds((r, h), dt), sds((r, h), dt), sds((r, h), f32), sds((r, h), f32)],
      launch, keep_r, carry.deter_parts, carry.stoch_parts, w.b_in, w.s_in, w.b_s, w.s_s)

  col = lambda gi, j: gi * nt + j
  w_spec = lambda rows: pl.BlockSpec((None, rows, tile), lambda gi, j: (gi, 0, j))
  tile_spec = pl.BlockSpec((r, tile), lambda gi, j: (0, col(gi, j)))
  u, ssq, h_in = _call(
      functools.partial(_core_hidden_kernel, dims, tile), 'rssm_core_hidden', (g, nt),
      [pl.BlockSpec((r, dg), lambda gi, j: (0, gi)), full((r,)), full((r, h)), full((r, h)),
       full((r, h)), w_spec(dg), w_spec(h), w_spec(h), w_spec(h),
       pl.BlockSpec((tile,), lambda gi, j: (col(gi, j),))],
      [tile_spec, pl.BlockSpec((None, r), lambda gi, j: (col(gi, j), 0)), tile_spec],
      [sds((r, d), f32), sds((g * nt, r), f32), sds((r, d), f32)],
      launch, carry.state.deter, keep_r, df, sf, action_feat, kw.w_hh, kw.w_hd, kw.w_hs, kw.w_ha,
      w.b_h)

  gate_w = lambda k: pl.BlockSpec((None, dg, tile), lambda gi, j: (gi, 0, k * nt + j))
  gate_b = lambda k: pl.BlockSpec((tile,), lambda gi, j: (gi * 3 * nt + k * nt + j,))
  deter, g_r, g_c, g_u = _call(
      functools.partial(_gates_kernel, dims, opts.k_chunk), 'rssm_gates', (g, nt),
      [pl.BlockSpec((r, dg), lambda gi, j: (0, gi)), full((g * nt, r)),
       pl.BlockSpec((dg,), lambda gi, j: (gi,)), gate_w(0), gate_w(1), gate_w(2),
       gate_b(0), gate_b(1), gate_b(2), tile_spec],
      [tile_spec] * 4, [sds((r, d), f32)] * 4,
      launch, u, ssq, w.s_c, w.w_g, w.w_g, w.w_g, w.b_g, w.b_g, w.b_g, h_in)

  dk = d // ks
  deter_parts = _call(
      functools.partial(_post_in_kernel, dims, opts.k_chunk), 'rssm_post_in', (2 * h // tp, ks),
      [pl.BlockSpec((r, dk), lambda n, k: (0, k)), pl.BlockSpec((dk, tp), lambda n, k: (k, n))],
      pl.BlockSpec((None, r, tp), lambda n, k: (k, 0, n)), sds((ks, r, 2 * h), f32),
      launch, deter, kw.w_pin)

  hp = h // np_
  logits, stoch, stoch_parts, p = _call(
      functools.partial(_post_head_kernel, dims, lpp), 'rssm_post_head', (np_,),
      [pl.BlockSpec((ks, r, h), lambda i: (0, 0, 0)), full((r, h)), full((h,)),
       pl.BlockSpec((h, lc), lambda i: (0, i)), pl.BlockSpec((lc,), lambda i: (i,)),
       pl.BlockSpec((r, lc), lambda i: (0, i)), pl.BlockSpec((lc, h), lambda i: (i, 0))],
      [pl.BlockSpec((r, lc), lambda i: (0, i)), pl.BlockSpec((r, lc), lambda i: (0, i)),
       pl.BlockSpec((None, r, h), lambda i: (i, 0, 0)), pl.BlockSpec((r, hp), lambda i: (0, i))],
      [sds((r, s * c), f32), sds((r, s * c), f32), sds((np_, r, h), f32), sds((r, h), f32)],
      launch, deter_parts, embed_proj, w.s_p, w.w_o, w.b_o, gumbel, w.w_s)

  stoch = stoch.reshape(r, s, c)
  logits = logits.reshape(r, s, c)
  new_carry = Carry(rssm_lib.RSSMState(deter, stoch), deter_parts, stoch_parts)
  rows = lambda x: x[:b]
  res = KernelResiduals(keep_r, h_in, a_in, a_st, u, ssq, g_r, g_c, g_u, p,
                        logits.reshape(r, s * c))
  return new_carry, rssm_lib.RSSMState(rows(deter), rows(stoch)), rows(logits), res


# ------------------------------------------------------------------ backward kernels
# rssm_fused.backward_step, split where a program needs what others compute: the softmax's
# cotangent over all latents (head), the posterior norm's row (post), the core norm's row
# (gates -> hidden), the sum over groups of the input features' cotangent (hidden_x), the
# input norms' rows (inputs).

def _head_bwd_kernel(dims, lpp, logits_ref, dnext_ref, tap_z_ref, tap_l_ref, w_o_ref,
                     total_ref, parts_ref):
  c, dt, mix = dims.classes, dims.dtype, dims.unimix
  part = None
  for l in range(lpp):
    cols = pl.ds(l * c, c)
    total = dnext_ref[:, cols] + tap_z_ref[:, cols]
    total_ref[:, cols] = total
    logits = logits_ref[:, cols]
    sm = jax.nn.softmax(logits, axis=-1)
    gp = (1.0 - mix) * total                      # z' = onehot + p - sg(p): dp = dz'
    d_logits = sm * (gp - jnp.sum(sm * gp, axis=1, keepdims=True)) + tap_l_ref[:, cols]
    term = pl_triton.dot(d_logits.astype(dt), w_o_ref[:, cols], trans_b=True)
    part = term if part is None else part + term
  parts_ref[...] = part


def _post_bwd_kernel(dims, parts_ref, p_ref, s_p_ref, w_p_ref, dnext_ref, tap_ref, g_r_ref,
                     g_c_ref, g_u_ref, h_in_ref, total_ref, d_r_ref, d_c_ref, d_u_ref, d_h_ref):
  dt = dims.dtype
  d_p = _norm_silu_bwd(p_ref[...], s_p_ref[...][None, :], jnp.sum(parts_ref[...], axis=0))
  total = dnext_ref[...] + tap_ref[...]
  total_ref[...] = total
  d_new = total + pl_triton.dot(d_p.astype(dt), w_p_ref[...], trans_b=True)
  g_c = g_c_ref[...]
  reset = jax.nn.sigmoid(g_r_ref[...])
  cand = jnp.tanh(reset * g_c)
  update = jax.nn.sigmoid(g_u_ref[...] - 1.0)
  d_pre = d_new * update * (1.0 - cand * cand)
  d_r_ref[...] = d_pre * g_c * reset * (1.0 - reset)
  d_c_ref[...] = d_pre * reset
  d_u_ref[...] = d_new * (cand - h_in_ref[...]) * update * (1.0 - update)
  d_h_ref[...] = d_new * (1.0 - update)


def _gates_bwd_kernel(dims, d_r_ref, d_c_ref, d_u_ref, w_r_ref, w_c_ref, w_u_ref, u_ref,
                      ssq_ref, s_c_ref, q_ref, qu_ref):
  dt = dims.dtype
  d_v = pl_triton.dot(d_r_ref[...].astype(dt), w_r_ref[...], trans_b=True)
  d_v += pl_triton.dot(d_c_ref[...].astype(dt), w_c_ref[...], trans_b=True)
  d_v += pl_triton.dot(d_u_ref[...].astype(dt), w_u_ref[...], trans_b=True)
  rr = _core_inv_rms(dims, ssq_ref)
  u = u_ref[...]
  scale = s_c_ref[...][None, :]
  n = u * rr * scale
  sig = jax.nn.sigmoid(n)
  q = d_v * sig * (1.0 + n * (1.0 - sig)) * scale
  q_ref[...] = q
  qu_ref[...] = jnp.sum(q * u, axis=1)


def _core_norm_bwd(dims, q, u, ssq_ref, qu_ref):
  """d_u = r q - u r^3 mean(q u) over the whole core row, from the partial sums."""
  rr = _core_inv_rms(dims, ssq_ref)
  mean_qu = (jnp.sum(qu_ref[...], axis=0) / dims.deter)[:, None]
  return rr * q - u * (rr * rr * rr) * mean_qu


def _hidden_h_bwd_kernel(dims, tile, chunk, q_ref, u_ref, ssq_ref, qu_ref, w_hh_ref, d_hd_ref,
                         d_uo_ref, d_hp_ref):
  dt = dims.dtype
  i = pl.program_id(1)
  operands = lambda ds: (_core_norm_bwd(dims, q_ref[:, ds], u_ref[:, ds], ssq_ref,
                                        qu_ref).astype(dt), w_hh_ref[:, ds])
  d_hp_ref[...] = d_hd_ref[...] + _dot_over_k(q_ref.shape[1], chunk, operands, d_hp_ref.shape,
                                              trans_b=True)
  cols = pl.ds(i * tile, tile)
  d_uo_ref[...] = _core_norm_bwd(dims, q_ref[:, cols], u_ref[:, cols], ssq_ref,
                                 qu_ref).astype(d_uo_ref.dtype)


def _hidden_x_bwd_kernel(chunk, d_u_ref, w_x_ref, d_x_ref):
  d_x_ref[...] = _dot_over_k(d_u_ref.shape[1], chunk, lambda ds: (d_u_ref[:, ds], w_x_ref[:, ds]),
                             d_x_ref.shape, trans_b=True)


def _inputs_bwd_kernel(dims, n_deter, d_x_ref, a_in_ref, a_st_ref, s_in_ref, s_s_ref, keep_ref,
                       w_in_ref, w_s_ref, d_hp_ref, d_h_ref, d_z_ref):
  h, dt = dims.hidden, dims.dtype
  n = pl.program_id(0)
  keep = keep_ref[...][:, None]

  @pl.when(n < n_deter)
  def _():
    d_a_in = _norm_silu_bwd(a_in_ref[...], s_in_ref[...][None, :], d_x_ref[:, pl.ds(0, h)])
    d_h = d_hp_ref[...] + pl_triton.dot(d_a_in.astype(dt), w_in_ref[...], trans_b=True)
    d_h_ref[...] = d_h * keep

  @pl.when(n >= n_deter)
  def _():
    d_a_st = _norm_silu_bwd(a_st_ref[...], s_s_ref[...][None, :], d_x_ref[:, pl.ds(h, h)])
    d_z_ref[...] = pl_triton.dot(d_a_st.astype(dt), w_s_ref[...], trans_b=True) * keep


def _backward(opts: Options, kw: KernelWeights, dims, res: KernelResiduals, d_next, taps):
  """rssm_fused.StepImpl.backward: rssm_fused.backward_step's arithmetic as six kernels."""
  b = taps[0].shape[0]
  d, h, s, c, g, dt = dims.deter, dims.hidden, dims.stoch, dims.classes, dims.blocks, dims.dtype
  r = res.h_in.shape[0]
  dg, tile = d // g, opts.core_tile
  nt = dg // tile
  lpp = opts.latents_per_program
  np_, lc, sc = s // lpp, lpp * c, s * c
  tb = opts.bwd_tile
  w = kw.w
  f32 = jnp.float32
  launch = (opts.num_warps, opts.num_stages)
  full = lambda shape: pl.BlockSpec(shape, lambda *_: (0,) * len(shape))
  sds = jax.ShapeDtypeStruct
  flat = lambda x: _pad(x.reshape(b, -1).astype(f32), r)
  d_deter, d_stoch = flat(d_next[0]), flat(d_next[1])
  tap_deter, tap_stoch, tap_logits = flat(taps[0]), flat(taps[1]), flat(taps[2])

  lat = pl.BlockSpec((r, lc), lambda i: (0, i))
  total_stoch, d_pf_parts = _call(
      functools.partial(_head_bwd_kernel, dims, lpp), 'rssm_head_bwd', (np_,),
      [lat, lat, lat, lat, pl.BlockSpec((h, lc), lambda i: (0, i))],
      [lat, pl.BlockSpec((None, r, h), lambda i: (i, 0, 0))],
      [sds((r, sc), f32), sds((np_, r, h), f32)],
      launch, res.logits, d_stoch, tap_stoch, tap_logits, w.w_o)

  col = pl.BlockSpec((r, tb), lambda n: (0, n))
  total_deter, d_gr, d_gc, d_gu, d_hd = _call(
      functools.partial(_post_bwd_kernel, dims), 'rssm_post_bwd', (d // tb,),
      [full((np_, r, h)), full((r, h)), full((h,)), pl.BlockSpec((tb, h), lambda n: (n, 0)),
       col, col, col, col, col, col],
      [col] * 5, [sds((r, d), f32)] * 5,
      launch, d_pf_parts, res.p, w.s_p, w.w_p, d_deter, tap_deter, res.g_r, res.g_c, res.g_u,
      res.h_in)

  group = pl.BlockSpec((r, dg), lambda gi, j: (0, gi))
  tile_spec = pl.BlockSpec((r, tile), lambda gi, j: (0, gi * nt + j))
  gate_w = lambda k: pl.BlockSpec((None, tile, dg), lambda gi, j: (gi, j, k))
  q, qu = _call(
      functools.partial(_gates_bwd_kernel, dims), 'rssm_gates_bwd', (g, nt),
      [group, group, group, gate_w(0), gate_w(1), gate_w(2), tile_spec, full((g * nt, r)),
       pl.BlockSpec((tile,), lambda gi, j: (gi * nt + j,))],
      [tile_spec, pl.BlockSpec((None, r), lambda gi, j: (gi * nt + j, 0))],
      [sds((r, d), f32), sds((g * nt, r), f32)],
      launch, d_gr, d_gc, d_gu, w.w_g, w.w_g, w.w_g, res.u, res.ssq, w.s_c)

  d_u, d_hp = _call(
      functools.partial(_hidden_h_bwd_kernel, dims, tile, opts.k_chunk), 'rssm_hidden_h_bwd', (g, nt),
      [group, group, full((g * nt, r)), full((g * nt, r)),
       pl.BlockSpec((None, tile, dg), lambda gi, j: (gi, j, 0)), tile_spec],
      [tile_spec, tile_spec], [sds((r, d), dt), sds((r, d), f32)],
      launch, q, res.u, res.ssq, qu, kw.w_hh, d_hd)

  d_x = _call(
      functools.partial(_hidden_x_bwd_kernel, opts.k_chunk), 'rssm_hidden_x_bwd', (2 * h // tb,),
      [full((r, d)), pl.BlockSpec((tb, d), lambda n: (n, 0))],
      pl.BlockSpec((r, tb), lambda n: (0, n)), sds((r, 2 * h), f32),
      launch, d_u, kw.w_x)

  nd = d // tb
  deter_block = lambda n: jnp.minimum(n, nd - 1)
  stoch_block = lambda n: jnp.maximum(n - nd, 0)
  d_h, d_z = _call(
      functools.partial(_inputs_bwd_kernel, dims, nd), 'rssm_inputs_bwd', (nd + sc // tb,),
      [full((r, 2 * h)), full((r, h)), full((r, h)), full((h,)), full((h,)), full((r,)),
       pl.BlockSpec((tb, h), lambda n: (deter_block(n), 0)),
       pl.BlockSpec((tb, h), lambda n: (stoch_block(n), 0)),
       pl.BlockSpec((r, tb), lambda n: (0, deter_block(n)))],
      [pl.BlockSpec((r, tb), lambda n: (0, deter_block(n))),
       pl.BlockSpec((r, tb), lambda n: (0, stoch_block(n)))],
      [sds((r, d), f32), sds((r, sc), f32)],
      launch, d_x, res.a_in, res.a_st, w.s_in, w.s_s, res.keep, w.w_in, w.w_s, d_hp)

  rows = lambda x: x[:b]
  d_prev = (rows(d_h), rows(d_z).reshape(b, s, c))
  totals = (rows(total_deter), rows(total_stoch).reshape(b, s, c))
  return d_prev, totals
