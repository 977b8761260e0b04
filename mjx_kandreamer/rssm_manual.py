"""The posterior scan with a hand-written backward recurrence (`observe_manual`).

Autodiff of `rssm.observe` puts a step's whole transposed graph into the backward loop, where
XLA runs it as tens of small GPU kernels per step, forward and backward. Here the step is written
out as its few matrix products and their elementwise prologues and epilogues, forward
(`forward_step`, which also returns what the backward needs) and backward (`backward_step`,
the chain rule written by hand). What runs in each sequential step is only what the
recurrence needs:

- forward: the step itself, from (h, z) to (h', z', posterior logits);
- backward: the cotangents of (h, z) from those of (h', z', logits); nothing else.

Everything that is not sequential is computed over all B x T steps at once: the embeddings'
share of the posterior layer before the scan, and after the backward scan one vjp of
`RSSM.post_step` over all rows, with each step's total output cotangent, for the gradients of
the parameters, the action features and the embeddings. The backward loop so carries no
parameter gradients. The same function and gradient as `rssm.observe`
(tests/test_rssm_manual.py), up to rounding: the products accumulate in float32, and the first
posterior layer adds its two halves (h' W_h + e W_e) before rounding.
Scope: one posterior layer (model.obs_layers = 1, the paper's value).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mjx_kandreamer import dists
from mjx_kandreamer import layers
from mjx_kandreamer import rssm as rssm_lib
from mjx_kandreamer.layers import RMS_EPS, rms_norm


class Dims(NamedTuple):
  deter: int
  hidden: int
  stoch: int
  classes: int
  blocks: int
  unimix: float
  dtype: Any


class StepWeights(NamedTuple):
  """The posterior step's parameters, arranged for its products (matrices in the compute
  dtype, vectors in float32)."""
  w_in: jax.Array     # [D, H]       deter input layer
  b_in: jax.Array     # [H]
  s_in: jax.Array     # [H]          its RMSNorm scale
  w_s: jax.Array      # [S*C, H]     stoch input layer
  b_s: jax.Array
  s_s: jax.Array
  w_h: jax.Array      # [G, D/G + 3H, D/G]  block-diagonal hidden layer
  b_h: jax.Array      # [D]
  s_c: jax.Array      # [D]          core RMSNorm scale
  w_g: jax.Array      # [G, D/G, 3D/G]      block-diagonal gates
  b_g: jax.Array      # [3D]  (per group: reset, candidate, update)
  w_p: jax.Array      # [D, H]       posterior layer, the h' rows
  s_p: jax.Array      # [H]
  w_o: jax.Array      # [H, S*C]     posterior logits
  b_o: jax.Array      # [S*C]


class Residuals(NamedTuple):
  """What a step keeps for its backward, per row (float32)."""
  keep: jax.Array     # [R, 1]   1 - is_first
  h_in: jax.Array     # [R, D]   h after the reset
  a_in: jax.Array     # [R, H]   deter input layer before its norm
  a_st: jax.Array     # [R, H]   stoch input layer before its norm
  u: jax.Array        # [R, D]   core hidden layer before its norm
  gates: jax.Array    # [R, G, 3D/G] gate pre-activations
  p: jax.Array        # [R, H]   posterior layer before its norm
  logits: jax.Array   # [R, S, C]


def dims_of(rssm: rssm_lib.RSSM) -> Dims:
  if rssm.obs_layers != 1:
    raise ValueError(f'the manual posterior scan computes one posterior layer; '
                     f'model.obs_layers is {rssm.obs_layers}')
  return Dims(rssm.deter, rssm.hidden, rssm.stoch, rssm.classes, rssm.blocks, rssm.unimix,
              rssm.dtype)


def step_weights(params, dims: Dims) -> StepWeights:
  """StepWeights from RSSM parameters ({'params': ...} or the inner dict)."""
  p = params.get('params', params)
  dt, f32 = dims.dtype, jnp.float32
  dense = lambda m: p[m]['linear']['dense']
  post = dense('post_layers_0')
  return StepWeights(
      dense('in_deter')['kernel'].astype(dt), dense('in_deter')['bias'].astype(f32),
      p['in_deter']['norm']['scale'].astype(f32),
      dense('in_stoch')['kernel'].astype(dt), dense('in_stoch')['bias'].astype(f32),
      p['in_stoch']['norm']['scale'].astype(f32),
      p['core_hidden']['kernel'].astype(dt), p['core_hidden']['bias'].astype(f32),
      p['core_norm']['scale'].astype(f32),
      p['core_gates']['kernel'].astype(dt), p['core_gates']['bias'].astype(f32),
      post['kernel'][:dims.deter].astype(dt), p['post_layers_0']['norm']['scale'].astype(f32),
      p['post_out']['dense']['kernel'].astype(dt), p['post_out']['dense']['bias'].astype(f32))


# ------------------------------------------------------------------ arithmetic pieces

def _norm_silu(a, scale):
  """silu(RMSNorm(a) * scale) in float32, the hidden layers' epilogue."""
  return jax.nn.silu(rms_norm(a, scale))


def _norm_silu_bwd(a, scale, dy):
  """The cotangent of `a` in y = _norm_silu(a, scale), from that of y.
  n = s a r with r = (mean(a^2) + eps)^-1/2: da = r q - a r^3 mean(q a), q = s dn."""
  r = jax.lax.rsqrt(jnp.mean(a * a, axis=-1, keepdims=True) + RMS_EPS)
  n = a * r * scale
  sig = jax.nn.sigmoid(n)
  q = dy * sig * (1.0 + n * (1.0 - sig)) * scale
  return r * q - a * (r * r * r) * jnp.mean(q * a, axis=-1, keepdims=True)


def _blocks(x, g):
  return x.reshape(*x.shape[:-1], g, x.shape[-1] // g)


def _gru(gates, h_in, g):
  """h' from the gate pre-activations [R, G, 3D/G] (reset, candidate, update per group)."""
  reset, cand, update = jnp.split(gates, 3, -1)
  flat = lambda t: t.reshape(*t.shape[:-2], -1)
  reset, cand, update = jax.nn.sigmoid(flat(reset)), flat(cand), jax.nn.sigmoid(flat(update) - 1.0)
  cand = jnp.tanh(reset * cand)
  return update * cand + (1.0 - update) * h_in


def _gru_bwd(gates, h_in, dh_new, g):
  """Cotangents of (gates [R, G, 3D/G], h_in) from that of h'."""
  reset, cand, update = jnp.split(gates, 3, -1)
  flat = lambda t: t.reshape(*t.shape[:-2], -1)
  pre_c = flat(cand)
  r, u = jax.nn.sigmoid(flat(reset)), jax.nn.sigmoid(flat(update) - 1.0)
  c = jnp.tanh(r * pre_c)
  d_pre = dh_new * u * (1.0 - c * c)                     # through tanh(r * pre_c)
  d_reset = d_pre * pre_c * r * (1.0 - r)
  d_cand = d_pre * r
  d_update = dh_new * (c - h_in) * u * (1.0 - u)
  d_gates = jnp.concatenate([_blocks(d_reset, g), _blocks(d_cand, g), _blocks(d_update, g)], -1)
  return d_gates, dh_new * (1.0 - u)


# ------------------------------------------------------------------ one step, both ways

def forward_step(w: StepWeights, dims: Dims, deter, stoch, keep, action_feat, embed_proj, gumbel):
  """One posterior step: (h', z' [R, S, C], logits [R, S, C], Residuals).
  keep = 1 - is_first [R, 1]; action_feat = RSSM.action_features of the previous action
  (already zero where is_first); embed_proj = RSSM.embed_projection(embed); gumbel [R, S, C]."""
  d, g, dt = dims.deter, dims.blocks, dims.dtype
  h_in = deter * keep
  z_in = stoch.reshape(stoch.shape[0], -1) * keep
  a_in = layers.matmul(h_in, w.w_in, dt) + w.b_in
  a_st = layers.matmul(z_in, w.w_s, dt) + w.b_s
  x = jnp.concatenate([_norm_silu(a_in, w.s_in), _norm_silu(a_st, w.s_s),
                       action_feat.astype(jnp.float32)], -1)
  x = jnp.broadcast_to(x[:, None, :], (x.shape[0], g, x.shape[-1]))
  inp = jnp.concatenate([_blocks(h_in, g), x], -1).astype(dt)
  u = layers.einsum('rgi,gio->rgo', inp, w.w_h, dt)
  u = u.reshape(-1, d) + w.b_h
  v = _blocks(_norm_silu(u, w.s_c), g).astype(dt)
  gates = layers.einsum('rgi,gio->rgo', v, w.w_g, dt)
  gates = gates + w.b_g.reshape(g, -1)
  deter_new = _gru(gates, h_in, g)
  p = layers.matmul(deter_new, w.w_p, dt) + embed_proj
  logits = layers.matmul(_norm_silu(p, w.s_p), w.w_o, dt) + w.b_o
  logits = logits.reshape(-1, dims.stoch, dims.classes)
  stoch_new = dists.straight_through_from_noise(gumbel, dists.unimix_probs(logits, dims.unimix))
  return deter_new, stoch_new, logits, Residuals(keep, h_in, a_in, a_st, u, gates, p, logits)


def backward_step(w: StepWeights, dims: Dims, res: Residuals, d_deter, d_stoch, d_logits):
  """Cotangents of the step's (deter, stoch) inputs from those of its (h', z', logits)
  outputs: the recurrence's share of the chain rule, and nothing else."""
  d, g, dt = dims.deter, dims.blocks, dims.dtype
  h = dims.hidden
  tr = lambda m: jnp.swapaxes(m, -1, -2)
  # z' = onehot + p - sg(p), p = (1 - unimix) softmax(logits) + unimix / C
  sm = jax.nn.softmax(res.logits, -1)
  gp = (1.0 - dims.unimix) * d_stoch
  d_log = sm * (gp - jnp.sum(sm * gp, -1, keepdims=True)) + d_logits
  d_pf = layers.matmul(d_log.reshape(d_log.shape[0], -1), tr(w.w_o), dt)
  d_p = _norm_silu_bwd(res.p, w.s_p, d_pf)
  d_new = d_deter + layers.matmul(d_p, tr(w.w_p), dt)
  d_gates, d_h = _gru_bwd(res.gates, res.h_in, d_new, g)
  d_v = layers.einsum('rgo,gio->rgi', d_gates, w.w_g, dt)
  d_u = _blocks(_norm_silu_bwd(res.u, w.s_c, d_v.reshape(-1, d)), g).astype(dt)
  d_inp = layers.einsum('rgo,gio->rgi', d_u, w.w_h, dt)
  d_h = d_h + d_inp[..., :d // g].reshape(-1, d)
  d_x = jnp.sum(d_inp[..., d // g:], 1)
  d_a_in = _norm_silu_bwd(res.a_in, w.s_in, d_x[:, :h])
  d_a_st = _norm_silu_bwd(res.a_st, w.s_s, d_x[:, h:2 * h])
  d_h = d_h + layers.matmul(d_a_in, tr(w.w_in), dt)
  d_z = layers.matmul(d_a_st, tr(w.w_s), dt).reshape(d_stoch.shape)
  return d_h * res.keep, d_z * res.keep[..., None]


# ------------------------------------------------------------------ the scan

def observe_manual(rssm: rssm_lib.RSSM, params, start: rssm_lib.RSSMState, prev_actions, embeds,
                  is_first, key, unroll: int = 1):
  """rssm.observe's outputs (states [B, T], posterior and prior logits [B, T, S, C], the last
  state) with the hand-written backward; the same sampling noise for the same key."""
  dims = dims_of(rssm)
  swap = lambda x: jnp.swapaxes(x, 0, 1)
  b, t = is_first.shape
  gumbel = rssm.latent_noise(key, (t, b))
  keep = 1.0 - is_first.astype(jnp.float32)[..., None]
  action_feat = rssm.apply(params, prev_actions * keep, method=rssm_lib.RSSM.action_features)
  run = _posterior_scan(rssm, dims, unroll)
  last, (states, post) = run(params, start, swap(action_feat), swap(embeds), swap(is_first), gumbel)
  states = jax.tree_util.tree_map(swap, states)
  prior = rssm.apply(params, states.deter, method=rssm_lib.RSSM.prior_logits)
  return states, swap(post), prior, last


def _posterior_scan(rssm, dims: Dims, unroll: int):
  """run(params, start, action_feat, embeds, is_first, gumbel), all time-major, returning
  (last state, (states, posterior logits)); its vjp is the hand-written one below."""
  Step = rssm_lib.RSSMState

  def forward(params, start, a, e, f, g):
    w = step_weights(params, dims)
    e_proj = rssm.apply(params, e, method=rssm_lib.RSSM.embed_projection)
    keep = 1.0 - f.astype(jnp.float32)[..., None]

    def body(state, inputs):
      a_t, e_t, k_t, g_t = inputs
      deter, stoch, logits, res = forward_step(w, dims, state.deter, state.stoch, k_t, a_t,
                                               e_t, g_t)
      new = Step(deter, stoch)
      return new, (new, logits, res)
    last, (states, post, res) = jax.lax.scan(body, start, (a, e_proj, keep, g), unroll=unroll)
    return last, (states, post), (w, res)

  @jax.custom_vjp
  def run(params, start, a, e, f, g):
    return forward(params, start, a, e, f, g)[:2]

  def run_fwd(params, start, a, e, f, g):
    last, out, (w, res) = forward(params, start, a, e, f, g)    # w: the weights, arranged once
    return (last, out), (params, w, start, out[0], res, a, e, f, g)

  def run_bwd(saved, ct):
    params, w, start, states, res, a, e, f, g = saved
    ct_last, (ct_states, ct_post) = ct

    def body(d_next, inputs):                         # d_next: from the step after this one
      res_t, tap_h, tap_z, tap_logits = inputs
      total = (d_next[0] + tap_h, d_next[1] + tap_z)  # this step's output cotangents
      return backward_step(w, dims, res_t, *total, tap_logits), total
    carry0 = (ct_last.deter, ct_last.stoch)
    (d_h0, d_z0), (d_deter, d_stoch) = jax.lax.scan(
        body, carry0, (res, ct_states.deter, ct_states.stoch, ct_post), reverse=True,
        unroll=unroll)
    # The parameters', actions' and embeddings' shares: one vjp of the plain step over all
    # T x B rows, with each step's total output cotangent.
    prev = jax.tree_util.tree_map(lambda s0, s: jnp.concatenate([s0[None], s[:-1]], 0),
                                  start, states)
    flat = lambda x: x.reshape(-1, *x.shape[2:])
    prev_flat = jax.tree_util.tree_map(flat, prev)
    step_fn = lambda p, a_, e_: rssm.apply(p, prev_flat, a_, e_, flat(f), flat(g),
                                           method=rssm_lib.RSSM.post_step)
    _, vjp = jax.vjp(step_fn, params, flat(a), flat(e))
    d_params, d_a, d_e = vjp((Step(flat(d_deter), flat(d_stoch)), flat(ct_post)))
    unflat = lambda x, like: x.reshape(like.shape)
    return (d_params, Step(d_h0, d_z0), unflat(d_a, a), unflat(d_e, e), None, None)

  run.defvjp(run_fwd, run_bwd)
  return run
