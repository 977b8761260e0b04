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
The backward is rssm_fused.backward_step (array code) for now.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from mjx_kandreamer import rssm as rssm_lib
from mjx_kandreamer import rssm_fused

EPS = rssm_fused.EPS


class Options(NamedTuple):
  core_tile: int = 32          # columns per core_hidden / gates program
  post_tile: int = 64          # columns per post_in program
  post_k_split: int = 4        # K slices of post_in (partial products summed by the readers)
  latents_per_program: int = 4  # post_head
  num_warps: int = 4


class KernelWeights(NamedTuple):
  w: rssm_fused.StepWeights
  w_hh: jax.Array     # [G, D/G, D/G]  core hidden layer, rows of the group's h slice
  w_hd: jax.Array     # [G, H, D/G]    rows of the deter features
  w_hs: jax.Array     # [G, H, D/G]    rows of the stoch features
  w_ha: jax.Array     # [G, H, D/G]    rows of the action features
  w_pin: jax.Array    # [D, 2H]        [W_post (h' rows) | W_in]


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
                             ('latents_per_program', o.latents_per_program, s)):
    if value < 1 or value & (value - 1) or whole % value:
      raise ValueError(f'rssm_pallas option {name} must be a power of two dividing {whole}, '
                       f'got {value}')
  if o.post_k_split < 1 or o.post_k_split & (o.post_k_split - 1) or d % o.post_k_split:
    raise ValueError(f'rssm_pallas option post_k_split must be a power of two dividing '
                     f'model.deter ({d}), got {o.post_k_split}')
  if o.core_tile < 16 or o.post_tile < 16:
    raise ValueError('rssm_pallas options core_tile and post_tile must be >= 16 (Triton blocks)')
  if h % (s // o.latents_per_program):
    raise ValueError(f'rssm_pallas: model.hidden ({h}) must divide into model.stoch / '
                     f'latents_per_program = {s // o.latents_per_program} programs')


def step_impl(dims: rssm_fused.Dims, **options) -> rssm_fused.StepImpl:
  opts = Options(**options)
  check_dims(dims, opts)
  return rssm_fused.StepImpl(functools.partial(_prepare, opts), functools.partial(_init, opts),
                             functools.partial(_forward, opts), _backward)


def _backward(kw: 'KernelWeights', dims, res, d_deter, d_stoch, d_logits):
  return rssm_fused.backward_step(kw.w, dims, res, d_deter, d_stoch, d_logits)


# ------------------------------------------------------------------ outside the scan

def _prepare(opts, w: rssm_fused.StepWeights, dims) -> KernelWeights:
  d, h, g = dims.deter, dims.hidden, dims.blocks
  dg = d // g
  w_h = w.w_h
  return KernelWeights(w, w_h[:, :dg], w_h[:, dg:dg + h], w_h[:, dg + h:dg + 2 * h],
                       w_h[:, dg + 2 * h:], jnp.concatenate([w.w_p, w.w_in], 1))


def _rows(b):
  return max(16, -(-b // 16) * 16)


def _pad(x, r):
  return x if x.shape[0] == r else jnp.pad(x, [(0, r - x.shape[0])] + [(0, 0)] * (x.ndim - 1))


def _init(opts, kw: KernelWeights, dims, state: rssm_lib.RSSMState) -> Carry:
  r, h = _rows(state.deter.shape[0]), dims.hidden
  ks, np_ = opts.post_k_split, dims.stoch // opts.latents_per_program
  deter = _pad(state.deter.astype(jnp.float32), r)
  stoch = _pad(state.stoch.astype(jnp.float32), r)
  deter_in = jnp.matmul(deter.astype(dims.dtype), kw.w.w_in, preferred_element_type=jnp.float32)
  stoch_in = jnp.matmul(stoch.reshape(r, -1).astype(dims.dtype), kw.w.w_s,
                        preferred_element_type=jnp.float32)
  deter_parts = jnp.zeros((ks, r, 2 * h), jnp.float32).at[0, :, h:].set(deter_in)
  stoch_parts = jnp.zeros((np_, r, h), jnp.float32).at[0].set(stoch_in)
  return Carry(rssm_lib.RSSMState(deter, stoch), deter_parts, stoch_parts)


# ------------------------------------------------------------------ kernels

def _norm_silu(a, scale):
  n = a * jax.lax.rsqrt(jnp.mean(a * a, axis=-1, keepdims=True) + EPS) * scale
  return n * jax.nn.sigmoid(n)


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


def _gates_kernel(dims, u_ref, ssq_ref, s_c_ref, w_r_ref, w_c_ref, w_u_ref, b_r_ref, b_c_ref,
                  b_u_ref, h_in_ref, h_new_ref, g_r_ref, g_c_ref, g_u_ref):
  dt = dims.dtype
  mean_sq = jnp.sum(ssq_ref[...], axis=0) / dims.deter                 # [R]
  n = u_ref[...] * jax.lax.rsqrt(mean_sq + EPS)[:, None] * s_c_ref[...][None, :]
  v = (n * jax.nn.sigmoid(n)).astype(dt)
  g_r = pl_triton.dot(v, w_r_ref[...]) + b_r_ref[...][None, :]
  g_c = pl_triton.dot(v, w_c_ref[...]) + b_c_ref[...][None, :]
  g_u = pl_triton.dot(v, w_u_ref[...]) + b_u_ref[...][None, :]
  g_r_ref[...], g_c_ref[...], g_u_ref[...] = g_r, g_c, g_u
  reset = jax.nn.sigmoid(g_r)
  cand = jnp.tanh(reset * g_c)
  update = jax.nn.sigmoid(g_u - 1.0)
  h_new_ref[...] = update * cand + (1.0 - update) * h_in_ref[...]


def _post_in_kernel(dims, h_ref, w_ref, out_ref):
  out_ref[...] = pl_triton.dot(h_ref[...].astype(dims.dtype), w_ref[...])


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
    e = jnp.exp(logits - jnp.max(logits, axis=1, keepdims=True))
    probs = (1.0 - dims.unimix) * (e / jnp.sum(e, axis=1, keepdims=True)) + dims.unimix / c
    idx = jnp.argmax(jnp.log(probs) + gumbel_ref[:, cols], axis=1)
    onehot = (jax.lax.broadcasted_iota(jnp.int32, logits.shape, 1) == idx[:, None])
    z = onehot.astype(jnp.float32) + probs - probs     # the value of onehot + p - sg(p)
    logits_ref[:, cols] = logits
    z_ref[:, cols] = z
    term = pl_triton.dot(z.astype(dt), w_s_ref[cols, :])
    part = term if part is None else part + term
  sparts_ref[...] = part
  hp = p_ref.shape[1]
  p_ref[...] = (jnp.sum(dparts_ref[:, :, pl.ds(i * hp, hp)], axis=0)
                + e_ref[:, pl.ds(i * hp, hp)])


# ------------------------------------------------------------------ one step

def _call(kernel, name, grid, in_specs, out_specs, out_shape, num_warps, *args):
  def call(interpret):
    extra = {} if interpret else {'compiler_params': _triton_params(num_warps)}
    return pl.pallas_call(kernel, out_shape=out_shape, grid=grid, in_specs=in_specs,
                          out_specs=out_specs, interpret=interpret, name=name, **extra)(*args)
  return jax.lax.platform_dependent(cuda=lambda: call(False), default=lambda: call(True))


def _triton_params(num_warps: int):
  return pl_triton.CompilerParams(num_warps=num_warps, num_stages=1)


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
  nw = opts.num_warps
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
      nw, keep_r, carry.deter_parts, carry.stoch_parts, w.b_in, w.s_in, w.b_s, w.s_s)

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
      nw, carry.state.deter, keep_r, df, sf, action_feat, kw.w_hh, kw.w_hd, kw.w_hs, kw.w_ha,
      w.b_h)

  gate_w = lambda k: pl.BlockSpec((None, dg, tile), lambda gi, j: (gi, 0, k * nt + j))
  gate_b = lambda k: pl.BlockSpec((tile,), lambda gi, j: (gi * 3 * nt + k * nt + j,))
  deter, g_r, g_c, g_u = _call(
      functools.partial(_gates_kernel, dims), 'rssm_gates', (g, nt),
      [pl.BlockSpec((r, dg), lambda gi, j: (0, gi)), full((g * nt, r)),
       pl.BlockSpec((dg,), lambda gi, j: (gi,)), gate_w(0), gate_w(1), gate_w(2),
       gate_b(0), gate_b(1), gate_b(2), tile_spec],
      [tile_spec] * 4, [sds((r, d), f32)] * 4,
      nw, u, ssq, w.s_c, w.w_g, w.w_g, w.w_g, w.b_g, w.b_g, w.b_g, h_in)

  dk = d // ks
  deter_parts = _call(
      functools.partial(_post_in_kernel, dims), 'rssm_post_in', (2 * h // tp, ks),
      [pl.BlockSpec((r, dk), lambda n, k: (0, k)), pl.BlockSpec((dk, tp), lambda n, k: (k, n))],
      pl.BlockSpec((None, r, tp), lambda n, k: (k, 0, n)), sds((ks, r, 2 * h), f32),
      nw, deter, kw.w_pin)

  hp = h // np_
  logits, stoch, stoch_parts, p = _call(
      functools.partial(_post_head_kernel, dims, lpp), 'rssm_post_head', (np_,),
      [pl.BlockSpec((ks, r, h), lambda i: (0, 0, 0)), full((r, h)), full((h,)),
       pl.BlockSpec((h, lc), lambda i: (0, i)), pl.BlockSpec((lc,), lambda i: (i,)),
       pl.BlockSpec((r, lc), lambda i: (0, i)), pl.BlockSpec((lc, h), lambda i: (i, 0))],
      [pl.BlockSpec((r, lc), lambda i: (0, i)), pl.BlockSpec((r, lc), lambda i: (0, i)),
       pl.BlockSpec((None, r, h), lambda i: (i, 0, 0)), pl.BlockSpec((r, hp), lambda i: (0, i))],
      [sds((r, s * c), f32), sds((r, s * c), f32), sds((np_, r, h), f32), sds((r, h), f32)],
      nw, deter_parts, embed_proj, w.s_p, w.w_o, w.b_o, gumbel, w.w_s)

  stoch = stoch.reshape(r, s, c)
  logits = logits.reshape(r, s, c)
  new_carry = Carry(rssm_lib.RSSMState(deter, stoch), deter_parts, stoch_parts)
  rows = lambda x: x[:b]
  gates = jnp.concatenate([x.reshape(r, g, dg) for x in (g_r, g_c, g_u)], -1)
  res = rssm_fused.Residuals(keep.astype(f32), rows(h_in), rows(a_in), rows(a_st), rows(u),
                             rows(gates), rows(p), rows(logits))
  return new_carry, rssm_lib.RSSMState(rows(deter), rows(stoch)), rows(logits), res
