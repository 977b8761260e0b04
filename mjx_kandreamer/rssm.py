"""DreamerV3's recurrent state-space model: block-diagonal GRU core, prior and posterior.

The sequence model is never swapped for a KAN (the paper keeps the GRU in every variant).

State: deter h [B, D] and stoch z one-hot [B, S, C] (S latents of C classes).
- core(h, z, a): a /= sg(max(1, |a|)); Linear(H) -> RMSNorm -> SiLU of h, of flat z and of a;
  concat (3H); `blocks` groups each see [their D/blocks slice of h, the 3H vector];
  block-diagonal Linear to D, RMSNorm, SiLU; block-diagonal Linear to 3D split per group into
  reset, candidate, update; r = sigmoid(r), c = tanh(r * c), u = sigmoid(u - 1);
  h' = u * c + (1 - u) * h.
- prior (img step): `img_layers` x [Linear(H) -> RMSNorm -> SiLU] on h', then Linear(S * C).
- posterior (obs step): concat(h', embed) -> `obs_layers` x [...] -> Linear(S * C).
- Categorical latents with `unimix`, sampled straight-through. On is_first, h, z and the
  previous action are reset to zero.

`observe` and `imagine` scan the steps over time with lax.scan (unroll configurable).

Initialisation and norms are the official code's (`embodied/jax/nets.py`): kernels truncated
normal with std 1 / sqrt(fan_in), fan_in all inputs of the layer (G * I for a block kernel),
biases zero, RMSNorm scale one with eps 1e-4, logit layers at outscale 1. Deliberate
differences, for precision: the deter state h, the GRU gates and the latent logits stay float32
where the official code keeps them in the compute dtype (bfloat16); the products still run in
the compute dtype.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mjx_kandreamer import dists, mixed
from mjx_kandreamer.kan import RMSNorm, dreamer_init, rms_norm
from mjx_kandreamer.nets import Linear


class RSSMState(NamedTuple):
  deter: jax.Array       # [B, D]
  stoch: jax.Array       # [B, S, C] one-hot (straight-through)


class BlockLinear(nn.Module):
  """Block-diagonal Linear: x [B, G, I] -> [B, G, O] with a kernel [G, I, O] and bias [G * O].

  The kernel's init counts all of the layer's inputs, fan_in = G * I, as the official
  `embodied/jax/nets.py` (`Initializer.compute_fans`: leading axes multiply the fan) does, so
  std = 1 / sqrt(G * I) and a block's outputs start with unit-scale pre-activations.
  """
  features_per_block: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    g, i = x.shape[-2:]
    kernel = self.param('kernel', dreamer_init((0, 1)), (g, i, self.features_per_block), jnp.float32)
    bias = self.param('bias', nn.initializers.zeros, (g * self.features_per_block,), jnp.float32)
    y = jnp.einsum('...gi,gio->...go', x.astype(self.dtype), kernel.astype(self.dtype))
    return y + bias.reshape(g, self.features_per_block).astype(self.dtype)


class DenseNormAct(nn.Module):
  """Linear -> RMSNorm -> SiLU, DreamerV3's hidden layer."""
  units: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    return nn.silu(RMSNorm(dtype=self.dtype, name='norm')(Linear(self.units, self.dtype, name='linear')(x)))


class RSSM(nn.Module):
  deter: int = 2048
  hidden: int = 256
  stoch: int = 32
  classes: int = 16
  blocks: int = 8
  img_layers: int = 2
  obs_layers: int = 1
  unimix: float = 0.01
  dtype: Any = jnp.float32

  def setup(self):
    if self.deter % self.blocks:
      raise ValueError(f'rssm.deter ({self.deter}) must be divisible by rssm.blocks ({self.blocks})')
    h, g, d, dt = self.hidden, self.blocks, self.deter, self.dtype
    self.in_deter = DenseNormAct(h, dt)
    self.in_stoch = DenseNormAct(h, dt)
    self.in_action = DenseNormAct(h, dt)
    self.core_hidden = BlockLinear(d // g, dt)
    self.core_norm = RMSNorm(dtype=dt)
    self.core_gates = BlockLinear(3 * d // g, dt)
    self.prior_layers = [DenseNormAct(h, dt) for _ in range(self.img_layers)]
    self.prior_out = Linear(self.stoch * self.classes, dt)
    self.post_layers = [DenseNormAct(h, dt) for _ in range(self.obs_layers)]
    self.post_out = Linear(self.stoch * self.classes, dt)

  def initial(self, batch: int) -> RSSMState:
    return RSSMState(jnp.zeros((batch, self.deter), jnp.float32),
                     jnp.zeros((batch, self.stoch, self.classes), jnp.float32))

  def action_features(self, action):
    """The action's input layer; `observe` applies it to all steps at once, outside the scan."""
    action = action / jax.lax.stop_gradient(jnp.maximum(1.0, jnp.abs(action)))
    return self.in_action(action)

  def core(self, deter, stoch, action):
    return self.core_from_features(deter, stoch, self.action_features(action))

  def core_from_features(self, deter, stoch, action_feat):
    return self._core(deter, self.in_deter(deter), stoch, action_feat)

  def _core(self, deter, deter_feat, stoch, action_feat):
    g, d = self.blocks, self.deter
    x = jnp.concatenate([deter_feat, self.in_stoch(stoch.reshape(*stoch.shape[:-2], -1)),
                         action_feat], -1)
    x = jnp.broadcast_to(x[..., None, :], (*x.shape[:-1], g, x.shape[-1]))
    h_blocks = deter.reshape(*deter.shape[:-1], g, d // g).astype(self.dtype)
    x = self.core_hidden(jnp.concatenate([h_blocks, x.astype(self.dtype)], -1))
    x = nn.silu(self.core_norm(x.reshape(*x.shape[:-2], d)))
    gates = self.core_gates(x.reshape(*x.shape[:-1], g, d // g)).astype(jnp.float32)
    reset, cand, update = jnp.split(gates, 3, axis=-1)        # per group, as the official code
    flat = lambda t: t.reshape(*t.shape[:-2], d)
    reset, cand, update = flat(reset), flat(cand), flat(update)
    reset = jax.nn.sigmoid(reset)
    cand = jnp.tanh(reset * cand)
    update = jax.nn.sigmoid(update - 1.0)
    return update * cand + (1.0 - update) * deter

  def _logits(self, x, layers, out):
    """layers, then the output Linear, as float32 logits [..., S, C]."""
    for layer in layers:
      x = layer(x)
    return out(x).astype(jnp.float32).reshape(*x.shape[:-1], self.stoch, self.classes)

  def prior_logits(self, deter):
    return self._logits(deter, self.prior_layers, self.prior_out)

  def post_logits(self, deter, embed):
    x = jnp.concatenate([deter.astype(self.dtype), embed.astype(self.dtype)], -1)
    return self._logits(x, self.post_layers, self.post_out)

  @staticmethod
  def _reset(state: RSSMState, is_first):
    """The state zeroed where is_first, and the keep mask 1 - is_first [..., 1]."""
    keep = 1.0 - is_first.astype(jnp.float32)[..., None]
    return RSSMState(state.deter * keep, state.stoch * keep[..., None]), keep

  def probs(self, logits):
    return dists.unimix_probs(logits, self.unimix)

  def latent_noise(self, key, lead_shape):
    """Gumbel noise [*lead_shape, S, C] for the straight-through samples of that many steps."""
    return jax.random.gumbel(key, (*lead_shape, self.stoch, self.classes), jnp.float32)

  def img_step(self, state: RSSMState, action, key):
    return self.prior_step(state, action, self.latent_noise(key, action.shape[:-1]))

  def prior_step(self, state: RSSMState, action, gumbel):
    """One imagination step with its sampling noise given (`latent_noise`)."""
    deter = self.core(state.deter, state.stoch, action)
    logits = self.prior_logits(deter)
    stoch = dists.straight_through_from_noise(gumbel, self.probs(logits))
    return RSSMState(deter, stoch), logits

  def obs_step(self, state: RSSMState, prev_action, embed, is_first, key):
    keep = 1.0 - is_first.astype(jnp.float32)[..., None]
    state, post = self.post_step(state, self.action_features(prev_action * keep), embed,
                                 is_first, self.latent_noise(key, is_first.shape))
    return state, post, self.prior_logits(state.deter)

  def post_step(self, state: RSSMState, action_feat, embed, is_first, gumbel):
    """The sequential part of a posterior step: reset on is_first, GRU, posterior, sample.
    action_feat = action_features(prev_action * (1 - is_first)); gumbel = latent_noise(...)."""
    state, _ = self._reset(state, is_first)
    deter = self.core_from_features(state.deter, state.stoch, action_feat)
    post = self.post_logits(deter, embed)
    stoch = dists.straight_through_from_noise(gumbel, self.probs(post))
    return RSSMState(deter, stoch), post

  # ------------------------------------------------------------ merged layers (observe only)
  # The first posterior layer is Linear(concat(h', e)) = h' W_h + e W_e + b, and the next
  # step's deter input layer starts with h' W_in. `observe(..., merge_layers=True)` computes
  # e W_e + b for all steps before the scan and h' [W_h | W_in] as one product per step: one
  # matrix product and one concatenation fewer in each step's chain, forward and backward.
  # Same parameters and values (up to the rounding of bf16 partial sums).

  def _dense(self, module: str):
    p = self.variables['params'][module]
    return p['linear']['dense']['kernel'], p['linear']['dense']['bias'], p['norm']['scale']

  def _matmul(self, x, kernel):
    """x @ kernel with operands in the compute dtype, accumulated and returned in float32: the
    partial sums of a split layer are added before any rounding to the compute dtype."""
    return mixed.matmul(x, kernel, self.dtype)

  def embed_projection(self, embed):
    """e W_e + b of the first posterior layer, for any leading shape (float32)."""
    kernel, bias, _ = self._dense('post_layers_0')
    return self._matmul(embed, kernel[self.deter:]) + bias

  def deter_projection(self, deter):
    """h W_in of the deter input layer, float32 (its bias is added in the step)."""
    kernel, _, _ = self._dense('in_deter')
    return self._matmul(deter, kernel)

  def post_step_merged(self, carry, action_feat, embed_proj, is_first, gumbel):
    """post_step on carry = (state, deter_projection(state.deter)) and embed_proj =
    embed_projection(embed); returns ((state', deter_projection(h')), posterior logits)."""
    state, deter_proj = carry
    state, keep = self._reset(state, is_first)
    k_in, b_in, s_in = self._dense('in_deter')
    k_post, _, s_post = self._dense('post_layers_0')
    dt, h = self.dtype, self.hidden
    deter_feat = nn.silu(rms_norm(deter_proj * keep + b_in, s_in, dtype=dt))
    deter = self._core(state.deter, deter_feat, state.stoch, action_feat)
    both = self._matmul(deter, jnp.concatenate([k_post[:self.deter], k_in], 1))
    x = nn.silu(rms_norm(both[..., :h] + embed_proj, s_post, dtype=dt))
    post = self._logits(x, self.post_layers[1:], self.post_out)
    stoch = dists.straight_through_from_noise(gumbel, self.probs(post))
    return (RSSMState(deter, stoch), both[..., h:]), post

  def __call__(self, state, prev_action, embed, is_first, key):
    """One observe step (used to initialise all parameters)."""
    return self.obs_step(state, prev_action, embed, is_first, key)


def observe(rssm: RSSM, params, start: RSSMState, prev_actions, embeds, is_first, key,
            unroll: int = 1, batched_param_grads: bool = False, merge_layers: bool = False):
  """Posterior rollout over time. Inputs are batch-major [B, T, ...]; returns states [B, T, ...],
  posterior and prior logits [B, T, S, C], and the last state.

  Equal in distribution to scanning `obs_step`, but what does not feed the recurrence (the
  action's input layer, the prior head, the sampling noise of every step) runs once over all
  B x T steps outside the scan: fewer, larger kernels in the sequential part, forward and
  backward. With `batched_param_grads` the backward scan carries no parameter gradients
  either (`_scan_with_batched_param_grads`); with `merge_layers` each step runs
  `RSSM.post_step_merged` (one matrix product fewer)."""
  swap = lambda x: jnp.swapaxes(x, 0, 1)
  b, t = is_first.shape
  gumbel = rssm.latent_noise(key, (t, b))                     # time-major, as the scan
  keep = 1.0 - is_first.astype(jnp.float32)[..., None]
  action_feat = rssm.apply(params, prev_actions * keep, method=RSSM.action_features)

  if merge_layers:
    embeds = rssm.apply(params, embeds, method=RSSM.embed_projection)
    carry0 = (start, rssm.apply(params, start.deter, method=RSSM.deter_projection))
    step_fn = lambda p, c, a, e, f, g: rssm.apply(p, c, a, e, f, g, method=RSSM.post_step_merged)
    state_of = lambda c: c[0]
  else:
    carry0 = start
    step_fn = lambda p, c, a, e, f, g: rssm.apply(p, c, a, e, f, g, method=RSSM.post_step)
    state_of = lambda c: c

  xs = (swap(action_feat), swap(embeds), swap(is_first), gumbel)
  if batched_param_grads:
    last, (carries, post) = _scan_with_batched_param_grads(step_fn, unroll)(params, carry0, *xs)
  else:
    def step(carry, inputs):
      carry, post = step_fn(params, carry, *inputs)
      return carry, (carry, post)
    last, (carries, post) = jax.lax.scan(step, carry0, xs, unroll=unroll)
  states = jax.tree_util.tree_map(swap, state_of(carries))
  prior = rssm.apply(params, states.deter, method=RSSM.prior_logits)
  return states, swap(post), prior, state_of(last)


def _scan_with_batched_param_grads(step_fn, unroll: int):
  """lax.scan of `step_fn(params, carry, a, e, f, g) -> (carry, post)` over time-major inputs
  (any carry pytree), returning (last carry, (carries, posts)), whose gradient computes the
  parameters' share outside the sequential part.

  Autodiff of a plain scan accumulates every weight's gradient inside the backward loop: per
  step and layer a gemm x_t^T dz_t, an add into the carry, bias and norm-scale reductions.
  Here the backward scan runs with the parameters held constant and yields only the cotangent
  of each step's outputs (through zero taps added to them); the parameter gradient
  sum_t (d step_t / d params)^T ct_t is then one vjp of the step applied to all T x B rows at
  once. Same gradient up to float summation order (tests/test_rssm.py)."""

  def tapped(params, start, taps, a, e, f, g):
    sg_params = jax.lax.stop_gradient(params)

    def body(state, inputs):
      tap, a_t, e_t, f_t, g_t = inputs
      new, post = step_fn(sg_params, state, a_t, e_t, f_t, g_t)
      new = jax.tree_util.tree_map(jnp.add, new, tap[0])
      post = post + tap[1]
      return new, (new, post)
    return jax.lax.scan(body, start, (taps, a, e, f, g), unroll=unroll)

  @jax.custom_vjp
  def run(params, start, a, e, f, g):
    taps = _zero_taps(start, g)
    return tapped(params, start, taps, a, e, f, g)

  def fwd(params, start, a, e, f, g):
    taps = _zero_taps(start, g)
    out, vjp_fn = jax.vjp(lambda s, tp, a_, e_: tapped(params, s, tp, a_, e_, f, g),
                          start, taps, a, e)
    return out, (vjp_fn, params, start, out[1][0], a, e, f, g)

  def bwd(res, ct):
    vjp_fn, params, start, states, a, e, f, g = res
    d_start, d_taps, d_a, d_e = vjp_fn(ct)
    # The state each step started from: the start, then the previous step's output.
    prev = jax.tree_util.tree_map(lambda s0, s: jnp.concatenate([s0[None], s[:-1]], 0),
                                  start, states)
    flat = lambda x: x.reshape(-1, *x.shape[2:])              # [T, B, ...] -> [T * B, ...]
    inputs = jax.tree_util.tree_map(flat, (prev, a, e, f, g))
    _, param_vjp = jax.vjp(lambda p: step_fn(p, *inputs), params)
    (d_params,) = param_vjp(jax.tree_util.tree_map(flat, d_taps))
    return d_params, d_start, d_a, d_e, None, None

  run.defvjp(fwd, bwd)
  return run


def _zero_taps(start, gumbel):
  """Zeros shaped like each step's outputs: (carry [T, B, ...], posterior logits [T, B, S, C])."""
  t = gumbel.shape[0]
  carry = jax.tree_util.tree_map(lambda x: jnp.zeros((t, *x.shape), x.dtype), start)
  return carry, jnp.zeros(gumbel.shape, jnp.float32)


def imagine(rssm: RSSM, params, start: RSSMState, policy: Callable, horizon: int, key,
            action_size: int, unroll: int = 1):
  """Prior rollout: a_t = policy(state_t, eps_t) with eps_t ~ N(0, 1) [B, action_size] the
  policy's sampling noise; returns states [H + 1, B, ...] (start first) and actions
  [H + 1, B, A] (the last action is the policy's at the final state). All noise is drawn
  before the scan, so its body holds only the network and the sampling arithmetic."""
  k_act, k_img = jax.random.split(key)
  batch = start.deter.shape[0]
  eps = jax.random.normal(k_act, (horizon + 1, batch, action_size), jnp.float32)
  gumbel = rssm.latent_noise(k_img, (horizon, batch))

  def step(state, inputs):
    e, g = inputs
    action = policy(state, e)
    nxt, _ = rssm.apply(params, state, action, g, method=RSSM.prior_step)
    return nxt, (state, action)

  last, (states, actions) = jax.lax.scan(step, start, (eps[:-1], gumbel), unroll=unroll)
  final_action = policy(last, eps[-1])
  states = jax.tree_util.tree_map(lambda s, l: jnp.concatenate([s, l[None]], 0), states, last)
  actions = jnp.concatenate([actions, final_action[None]], 0)
  return states, actions


def kl_losses(post_logits, prior_logits, unimix: float = 0.01, free_nats: float = 1.0):
  """DreamerV3's dynamics and representation losses per (b, t), KL summed over the latents.

  dyn = max(free, KL[sg(post) || prior]); rep = max(free, KL[post || sg(prior)]).
  """
  post = dists.unimix_probs(post_logits, unimix)
  prior = dists.unimix_probs(prior_logits, unimix)
  sg = jax.lax.stop_gradient
  dyn = jnp.sum(dists.categorical_kl(sg(post), prior), -1)
  rep = jnp.sum(dists.categorical_kl(post, sg(prior)), -1)
  return jnp.maximum(free_nats, dyn), jnp.maximum(free_nats, rep)
