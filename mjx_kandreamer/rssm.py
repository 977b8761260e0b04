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

from mjx_kandreamer import dists
from mjx_kandreamer.layers import BlockLinear, DenseNormAct, Linear, RMSNorm, matmul


class RSSMState(NamedTuple):
  deter: jax.Array       # [B, D]
  stoch: jax.Array       # [B, S, C] one-hot (straight-through)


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
    """The GRU step h' from h, z and the action's input-layer features."""
    g, d = self.blocks, self.deter
    x = jnp.concatenate([self.in_deter(deter), self.in_stoch(stoch.reshape(*stoch.shape[:-2], -1)),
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

  def embed_projection(self, embed):
    """e W_e + b of the first posterior layer (its embedding rows), float32, for any leading
    shape: rssm_manual computes it for all steps before the scan."""
    p = self.variables['params']['post_layers_0']['linear']['dense']
    return matmul(embed, p['kernel'][self.deter:], self.dtype) + p['bias']

  def __call__(self, state, prev_action, embed, is_first, key):
    """One observe step (used to initialise all parameters)."""
    return self.obs_step(state, prev_action, embed, is_first, key)


def observe(rssm: RSSM, params, start: RSSMState, prev_actions, embeds, is_first, key,
            unroll: int = 1):
  """Posterior rollout over time, differentiated by autodiff. Inputs are batch-major
  [B, T, ...]; returns states [B, T, ...], posterior and prior logits [B, T, S, C], and the
  last state.

  Equal in distribution to scanning `obs_step`, but what does not feed the recurrence (the
  action's input layer, the prior head, the sampling noise of every step) runs once over all
  B x T steps outside the scan: fewer, larger kernels in the sequential part."""
  swap = lambda x: jnp.swapaxes(x, 0, 1)
  b, t = is_first.shape
  gumbel = rssm.latent_noise(key, (t, b))                     # time-major, as the scan
  keep = 1.0 - is_first.astype(jnp.float32)[..., None]
  action_feat = rssm.apply(params, prev_actions * keep, method=RSSM.action_features)

  def step(state, inputs):
    state, post = rssm.apply(params, state, *inputs, method=RSSM.post_step)
    return state, (state, post)
  xs = (swap(action_feat), swap(embeds), swap(is_first), gumbel)
  last, (states, post) = jax.lax.scan(step, start, xs, unroll=unroll)
  states = jax.tree_util.tree_map(swap, states)
  prior = rssm.apply(params, states.deter, method=RSSM.prior_logits)
  return states, swap(post), prior, last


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
