"""The DreamerV3 agent: world-model loss, imagination, actor-critic losses, policy, one update.

Everything is a pure function of pytrees, so `update` jit-compiles, scans and vmaps:
- `AgentState`: params of every module (one dict), the slow critic, optimizer state, the
  return-normalisation EMAs and the update counter.
- `Agent.update(state, batch, key)` -> (state, metrics, latents): world model on the replayed
  sequences (posterior scan, image / reward / continue / KL losses), imagination of
  `imag_horizon` steps from every posterior state, REINFORCE actor and two-hot critic with the
  slow-critic regulariser, the replay value loss (gradients into the world model), one optimizer
  step over all modules (AGC -> LaProp), then the slow-critic EMA. `latents` are the fresh
  posterior states for the replay's write-back.
- `Agent.policy(params, carry, image, is_first, key)` -> (action, carry) for acting.

Batches are batch-major dicts of [B, K + T, ...] arrays, K = train.replay_context: image uint8,
action (the action taken at that step), reward (received on arriving at that step), is_first,
is_last, is_terminal, and the stored latent deter [.., D] / stoch [.., S, C]. The latent of step
K - 1 seeds the posterior scan; losses cover the last T steps (DreamerV3's replay context).

Formulas (../shared/spec/DREAMERV3.md): lambda return R_t = r_{t+1} + c_{t+1} ((1 - lam) v_{t+1}
+ lam R_{t+1}), R_H = v_H; weights cumprod(c); advantage (R - v) / max(limit, EMA P95 - EMA P5).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjx_kandreamer import dists, heads, optim
from mjx_kandreamer import rssm as rssm_lib
from mjx_kandreamer import rssm_manual
from mjx_kandreamer import nets
from mjx_kandreamer.config import Config
from mjx_kandreamer.nets import make_backbone

sg = jax.lax.stop_gradient
MODULES = ('encoder', 'rssm', 'decoder', 'reward', 'continue', 'actor', 'critic')


class RetNorm(NamedTuple):
  lo: jax.Array
  hi: jax.Array


class AgentState(NamedTuple):
  params: dict
  slow_critic: Any
  opt_state: Any
  retnorm: RetNorm
  updates: jax.Array


class PolicyCarry(NamedTuple):
  latent: rssm_lib.RSSMState
  prev_action: jax.Array


def linear_recurrence(a, g, last):
  """R_t = a_t + g_t R_{t+1} for t = T-1 .. 0, R_T = last; a, g [N, T], last [N] -> R [N, T].

  A log-depth associative scan over the affine maps x -> a_t + g_t x instead of T sequential
  steps: each step of a lax.scan is its own handful of tiny kernels on the GPU, and the
  replay return would need 63 of them."""
  def compose(later, earlier):                   # earlier o later: x -> a_e + g_e (a_l + g_l x)
    (a_l, g_l), (a_e, g_e) = later, earlier
    return a_e + g_e * a_l, g_e * g_l
  acc, gain = jax.lax.associative_scan(compose, (a, g), reverse=True, axis=1)
  return acc + gain * last[:, None]


def lambda_return(reward, cont, value, lam: float):
  """R_t = r_{t+1} + c_{t+1} ((1 - lam) v_{t+1} + lam R_{t+1}), R_H = v_H.

  Inputs [N, H + 1] (index 0 is the start state); returns [N, H] for t = 0 .. H - 1.
  """
  a = reward[:, 1:] + cont[:, 1:] * (1.0 - lam) * value[:, 1:]
  return linear_recurrence(a, cont[:, 1:] * lam, value[:, -1])


def replay_return(reward, is_last, is_terminal, boot, disc: float, lam: float):
  """DreamerV3's return on replayed steps, bootstrapped from imagined returns `boot`.

  live_t = (1 - term_t) disc, cont_t = (1 - last_t) lam,
  R_t = r_{t+1} + live_{t+1} ((1 - cont_{t+1}) boot_{t+1} + cont_{t+1} R_{t+1}), R_{T-1} = boot_{T-1}.
  Inputs [N, T]; returns [N, T - 1].
  """
  live = (1.0 - is_terminal.astype(jnp.float32)[:, 1:]) * disc
  cont = (1.0 - is_last.astype(jnp.float32)[:, 1:]) * lam
  a = reward[:, 1:] + live * (1.0 - cont) * boot[:, 1:]
  return linear_recurrence(a, live * cont, boot[:, -1])


def update_retnorm(norm: RetNorm, returns, decay: float, low: float, high: float) -> RetNorm:
  """EMA (from 0, no debiasing) of the low / high percentiles of all returns."""
  flat = sg(returns).reshape(-1).astype(jnp.float32)
  lo, hi = jnp.percentile(flat, jnp.array([low, high]))
  return RetNorm(decay * norm.lo + (1 - decay) * lo, decay * norm.hi + (1 - decay) * hi)


def retnorm_scale(norm: RetNorm, limit: float):
  return jnp.maximum(limit, norm.hi - norm.lo)


def features(state: rssm_lib.RSSMState):
  """feat = concat(deter, flat stoch) [..., D + S * C]: the heads' and the decoder's input."""
  stoch = state.stoch.reshape(*state.stoch.shape[:-2], -1)
  return jnp.concatenate([state.deter.astype(stoch.dtype), stoch], -1)


def _mean_tree(tree):
  return jax.tree_util.tree_map(jnp.mean, tree)


class Agent:
  """Builds every module from the config; holds no state (AgentState does)."""

  def __init__(self, cfg: Config, action_size: int):
    self.cfg = cfg
    m = cfg.model
    self.action_size = action_size
    self.image_shape = (cfg.env.image_size, cfg.env.image_size, 3)
    self.dtype = jnp.bfloat16 if cfg.impl.compute_dtype == 'bfloat16' else jnp.float32
    self.feat_size = m.deter + m.stoch * m.classes
    self.bins = dists.twohot_bins(m.twohot_bins, -m.twohot_range, m.twohot_range)
    self.rssm = rssm_lib.RSSM(m.deter, m.hidden, m.stoch, m.classes, m.blocks, m.img_layers,
                              m.obs_layers, m.unimix, dtype=self.dtype)
    spec = lambda name: nets.Spec(name, dtype=self.dtype, image_shape=self.image_shape,
                                  deter=m.deter, decoder_subpixel=cfg.impl.decoder_subpixel)
    backbone = lambda name: (m[name].kind, m[name].width, m[name].depth)
    self.encoder = make_backbone(spec('encoder'), *backbone('encoder'),
                                 nets.options(cfg, m.encoder.kind))
    self.decoder = make_backbone(spec('decoder'), *backbone('decoder'),
                                 nets.options(cfg, m.decoder.kind))
    outs = {'reward': (m.twohot_bins, 0.0), 'continue': (1, 1.0),
            'actor': (2 * action_size, m.actor_out_scale), 'critic': (m.twohot_bins, 0.0)}
    self.heads = {name: heads.Head(name, *backbone(name), n_out, scale,
                                   nets.options(cfg, m[name].kind), self.dtype)
                  for name, (n_out, scale) in outs.items()}
    o = cfg.optim
    self.optimizer = optim.make_optimizer(o.lr, o.warmup, o.agc, o.eps, o.beta1, o.beta2,
                                          pmin=o.agc_pmin)

  # ---------------------------------------------------------------- parameters and state

  def init_params(self, key) -> dict:
    keys = dict(zip(MODULES, jax.random.split(key, len(MODULES))))
    image = jnp.zeros((1, *self.image_shape), jnp.uint8)
    p = {'encoder': self.encoder.init(keys['encoder'], image)['params']}
    embed = self.encoder.apply({'params': p['encoder']}, image)
    state = self.rssm.initial(1)
    p['rssm'] = self.rssm.init(keys['rssm'], state, jnp.zeros((1, self.action_size)), embed,
                               jnp.ones((1,), bool), keys['rssm'])['params']
    feat = jnp.zeros((1, self.feat_size), jnp.float32)
    p['decoder'] = self.decoder.init(keys['decoder'], feat)['params']
    for name, head in self.heads.items():
      p[name] = head.init(keys[name], feat)['params']
    return p

  def init_state(self, key) -> AgentState:
    params = self.init_params(key)
    return AgentState(params, jax.tree_util.tree_map(jnp.copy, params['critic']),
                      self.optimizer.init(params), RetNorm(jnp.zeros(()), jnp.zeros(())),
                      jnp.zeros((), jnp.int32))

  def param_counts(self, params) -> dict:
    count = lambda t: int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(t)))
    return {name: count(params[name]) for name in MODULES}

  def initial_carry(self, batch: int) -> PolicyCarry:
    return PolicyCarry(self.rssm.initial(batch), jnp.zeros((batch, self.action_size), jnp.float32))

  # ---------------------------------------------------------------- acting

  def actor_dist(self, actor_params, feat):
    m = self.cfg.model
    raw = self.heads['actor'].apply({'params': actor_params}, feat)
    return heads.actor_dist(raw, m.actor_min_std, m.actor_max_std)

  def policy(self, params, carry: PolicyCarry, image, is_first, key, sample: bool = True):
    """One acting step for N environments: image [N, H, W, 3] uint8, is_first [N]."""
    k_obs, k_act = jax.random.split(key)
    embed = self.encoder.apply({'params': params['encoder']}, image)
    latent, _, _ = self.rssm.apply({'params': params['rssm']}, carry.latent, carry.prev_action,
                                   embed, is_first, k_obs, method=rssm_lib.RSSM.obs_step)
    dist = self.actor_dist(params['actor'], features(latent))
    action = dist.sample(k_act) if sample else dist.mean
    return action, PolicyCarry(latent, action)

  def openloop(self, params, batch, key, context: int):
    """DreamerV3's open-loop report: the posterior over the first `context` steps, then the
    prior driven by the replayed actions alone. Returns (true, model) uint8 [B, T, H, W, 3],
    where `model` is the reconstruction for t < context and the imagined frame after."""
    start, prev, obs = self.split_context(batch)
    t = obs['is_first'].shape[1]
    if not 0 < context < t:
      raise ValueError(f'openloop: context {context} must be in 1..{t - 1} (the batch has {t} steps)')
    k_obs, k_img = jax.random.split(key)
    embed = self.encoder.apply({'params': params['encoder']}, obs['image'][:, :context])
    states, _, _, last = self.observe(params['rssm'], start, prev[:, :context], embed,
                                      obs['is_first'][:, :context], k_obs)

    def step(state, inputs):
      action, k = inputs
      nxt, _ = self.rssm.apply({'params': params['rssm']}, state, action, k,
                               method=rssm_lib.RSSM.img_step)
      return nxt, nxt

    keys = jax.random.split(k_img, t - context)
    _, imagined = jax.lax.scan(step, last, (jnp.swapaxes(prev[:, context:], 0, 1), keys))
    imagined = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), imagined)
    feat = jnp.concatenate([features(states), features(imagined)], 1)
    recon = self.decoder.apply({'params': params['decoder']}, feat.astype(self.dtype))
    model = jnp.round(jnp.clip(recon.astype(jnp.float32), 0.0, 1.0) * 255).astype(jnp.uint8)
    return obs['image'], model

  # ---------------------------------------------------------------- losses

  def observe(self, rssm_params, start, prev_actions, embed, is_first, key):
    """The posterior scan with its hand-written backward (rssm_manual.py): the function and
    gradient of rssm.observe, faster than its autodiff (BENCHMARKS.md)."""
    return rssm_manual.observe_manual(self.rssm, {'params': rssm_params}, start, prev_actions,
                                      embed, is_first, key, unroll=self.cfg.impl.observe_unroll)

  def observe_autodiff(self, rssm_params, start, prev_actions, embed, is_first, key):
    """`observe` through rssm.observe, differentiated by autodiff: the reference the
    hand-written backward is checked against (tests/test_agent.py, observe_grads.py)."""
    return rssm_lib.observe(self.rssm, {'params': rssm_params}, start, prev_actions, embed,
                            is_first, key, unroll=self.cfg.impl.observe_unroll)

  def split_context(self, batch):
    k = self.cfg.train.replay_context
    rest = {key: v[:, k:] for key, v in batch.items()}
    if k == 0:
      b = batch['action'].shape[0]
      start = self.rssm.initial(b)
      prev = jnp.concatenate([jnp.zeros_like(batch['action'][:, :1]), batch['action'][:, :-1]], 1)
    else:
      start = rssm_lib.RSSMState(batch['deter'][:, k - 1].astype(jnp.float32),
                                 batch['stoch'][:, k - 1].astype(jnp.float32))
      prev = batch['action'][:, k - 1:-1]
    return start, prev, rest

  def head(self, name: str, head_params, x):
    """The raw outputs of head `name` (reward, continue, actor, critic) on features x."""
    return self.heads[name].apply({'params': head_params}, x)

  def world_model_losses(self, params, start, prev_actions, obs, key):
    """Image, reward, continue and KL losses per (b, t); the posterior states, their features,
    the posterior logits and the reward head's distribution."""
    m, ac, sc = self.cfg.model, self.cfg.ac, self.cfg.loss
    embed = self.encoder.apply({'params': params['encoder']}, obs['image'])
    states, post, prior, _ = self.observe(params['rssm'], start, prev_actions, embed,
                                          obs['is_first'], key)
    feat = features(states)
    recon = self.decoder.apply({'params': params['decoder']}, feat.astype(self.dtype))
    target = obs['image'].astype(jnp.float32) / 255.0
    losses = {'image': jnp.sum(jnp.square(recon - target), (-3, -2, -1))}
    reward_dist = dists.TwoHot(self.head('reward', params['reward'], feat), self.bins)
    losses['reward'] = -reward_dist.log_prob(obs['reward'])
    cont_target = (1.0 - obs['is_terminal'].astype(jnp.float32)) * (1.0 - 1.0 / ac.discount_horizon)
    losses['continue'] = heads.bernoulli_nll(self.head('continue', params['continue'], feat)[..., 0],
                                             cont_target)
    losses['dyn'], losses['rep'] = rssm_lib.kl_losses(post, prior, m.unimix, sc.free_nats)
    return losses, states, feat, post, reward_dist

  def imagine(self, frozen, states, key):
    """Imagined features [N, H + 1, F] and actions [N, H + 1, A] from every posterior state
    (N = B T) with the frozen parameters: the rollout carries no gradient."""
    n = states.deter.shape[0] * states.deter.shape[1]
    starts = jax.tree_util.tree_map(lambda x: sg(x).reshape(n, *x.shape[2:]), states)

    def policy_fn(state, eps):
      return self.actor_dist(frozen['actor'], features(state)).sample_from_noise(eps)

    img_states, img_actions = rssm_lib.imagine(
        self.rssm, {'params': frozen['rssm']}, starts, policy_fn, self.cfg.ac.imag_horizon, key,
        self.action_size, unroll=self.cfg.impl.imagine_unroll)
    swap = lambda x: jnp.swapaxes(x, 0, 1)                     # -> [N, H + 1, ...]
    return sg(features(jax.tree_util.tree_map(swap, img_states))), sg(swap(img_actions))

  def actor_critic_losses(self, params, frozen, slow_critic, retnorm, img_feat, img_actions):
    """Policy and value losses per (n, h) on the imagined trajectories; the updated return
    normaliser and the statistics the metrics report (ret, value, adv, entropy, scale)."""
    ac = self.cfg.ac
    img_reward = dists.TwoHot(self.head('reward', frozen['reward'], img_feat), self.bins).mean()
    img_cont = jax.nn.sigmoid(self.head('continue', frozen['continue'], img_feat)[..., 0])
    critic = dists.TwoHot(self.head('critic', params['critic'], img_feat), self.bins)
    slow = dists.TwoHot(self.head('critic', slow_critic, img_feat), self.bins)
    value = critic.mean()
    ret = lambda_return(img_reward, img_cont, value, ac.return_lambda)       # [N, H]
    weight = sg(jnp.cumprod(img_cont, 1))[:, :-1]
    retnorm = update_retnorm(retnorm, ret, ac.retnorm_decay, ac.retnorm_low, ac.retnorm_high)
    scale = retnorm_scale(retnorm, ac.retnorm_limit)
    adv = sg((ret - value[:, :-1]) / scale)
    policy = self.actor_dist(params['actor'], img_feat)
    logpi = policy.log_prob(img_actions)[:, :-1]
    entropy = policy.entropy()[:, :-1]
    value_nll = -critic.log_prob(sg(jnp.pad(ret, ((0, 0), (0, 1)))))
    slow_nll = -critic.log_prob(sg(slow.mean()))
    losses = {'policy': -weight * (logpi * adv + ac.actor_entropy * entropy),
              'value': weight * (value_nll + ac.slow_reg * slow_nll)[:, :-1]}
    stats = dict(ret=ret, value=value, adv=adv, entropy=entropy, scale=scale)
    return losses, retnorm, stats

  def replay_value_loss(self, params, slow_critic, feat, obs, imagined_ret):
    """The critic's loss on the real sequence's returns, bootstrapped from the imagined R_0,
    per (b, t); its gradient reaches the world model through feat."""
    ac = self.cfg.ac
    b, t = obs['is_first'].shape
    boot = sg(imagined_ret[:, 0]).reshape(b, t)
    rep_critic = dists.TwoHot(self.head('critic', params['critic'], feat), self.bins)
    rep_slow = dists.TwoHot(self.head('critic', slow_critic, sg(feat)), self.bins)
    rep_ret = replay_return(obs['reward'], obs['is_last'], obs['is_terminal'], boot,
                            1.0 - 1.0 / ac.discount_horizon, ac.return_lambda)
    rep_weight = 1.0 - obs['is_last'].astype(jnp.float32)[:, :-1]
    rep_nll = -rep_critic.log_prob(sg(jnp.pad(rep_ret, ((0, 0), (0, 1)))))
    rep_slow_nll = -rep_critic.log_prob(sg(rep_slow.mean()))
    return rep_weight * (rep_nll + ac.slow_reg * rep_slow_nll)[:, :-1]

  def loss(self, params, slow_critic, retnorm: RetNorm, batch, key):
    """The total loss, sum_k beta_k mean(loss_k), and (metrics, return normaliser, the fresh
    posterior latents [B, T, ...])."""
    m, sc = self.cfg.model, self.cfg.loss
    k_obs, k_img = jax.random.split(key)
    start, prev_actions, obs = self.split_context(batch)
    losses, states, feat, post, reward_dist = self.world_model_losses(params, start, prev_actions,
                                                                      obs, k_obs)
    frozen = sg(params)
    img_feat, img_actions = self.imagine(frozen, states, k_img)
    ac_losses, retnorm, st = self.actor_critic_losses(params, frozen, slow_critic, retnorm,
                                                      img_feat, img_actions)
    losses.update(ac_losses)
    losses['repval'] = self.replay_value_loss(params, slow_critic, feat, obs, st['ret'])
    scales = {'image': sc.image, 'reward': sc.reward, 'continue': sc.continue_, 'dyn': sc.dyn,
              'rep': sc.rep, 'policy': sc.policy, 'value': sc.value, 'repval': sc.repval}
    means = _mean_tree(losses)
    total = sum(scales[k] * means[k] for k in scales)
    metrics = {f'loss/{k}': v for k, v in means.items()}
    metrics.update({
        'loss/total': total,
        'ac/retnorm_scale': st['scale'], 'ac/retnorm_lo': retnorm.lo, 'ac/retnorm_hi': retnorm.hi,
        'ac/policy_entropy': jnp.mean(st['entropy']), 'ac/return': jnp.mean(st['ret']),
        'ac/value': jnp.mean(st['value']), 'ac/adv_abs': jnp.mean(jnp.abs(st['adv'])),
        'wm/post_entropy': jnp.mean(jnp.sum(dists.categorical_entropy(
            dists.unimix_probs(post, m.unimix)), -1)),
        'wm/reward_pred': jnp.mean(sg(reward_dist.mean())),
    })
    latents = jax.tree_util.tree_map(sg, states)
    return total, (metrics, retnorm, latents)

  # ---------------------------------------------------------------- one update

  def update(self, state: AgentState, batch, key):
    """One optimizer step on `batch`; returns (state, metrics, latents [B, T, ...])."""
    grad_fn = jax.grad(self.loss, has_aux=True)
    grads, (metrics, retnorm, latents) = grad_fn(state.params, state.slow_critic, state.retnorm,
                                                 batch, key)
    updates, opt_state = self.optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    ac = self.cfg.ac
    mix = jnp.where(state.updates % ac.slow_critic_every == 0, ac.slow_critic_rate, 0.0)
    slow = jax.tree_util.tree_map(lambda s, p: (1 - mix) * s + mix * p, state.slow_critic,
                                  params['critic'])
    grad_norm = optax.tree.norm(grads)
    metrics = dict(metrics, **{'opt/grad_norm': grad_norm,
                               'opt/finite': jnp.isfinite(grad_norm) & jnp.isfinite(metrics['loss/total'])})
    return AgentState(params, slow, opt_state, retnorm, state.updates + 1), metrics, latents
