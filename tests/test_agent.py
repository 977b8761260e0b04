"""The agent: returns and normalisation by hand, heads at init, one full update, learning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import agent as agent_lib
from mjx_kandreamer import config, dists, heads

VARIANTS = ('baseline', 'kan_vis', 'fkan_vis', 'kan_pred', 'fkan_pred', 'kan_ac', 'fkan_ac')
MODULES = ('encoder', 'decoder', 'reward', 'continue', 'actor', 'critic')


def test_lambda_return_by_hand():
  # H = 2, lam = 0.5: R_2 = v_2 = 20; R_1 = 2 + 1 (0.5 * 20 + 0.5 * 20) = 22;
  # R_0 = 1 + 0.5 (0.5 * 10 + 0.5 * 22) = 9.
  r = jnp.array([[0.0, 1.0, 2.0]])
  c = jnp.array([[1.0, 0.5, 1.0]])
  v = jnp.array([[0.0, 10.0, 20.0]])
  np.testing.assert_allclose(agent_lib.lambda_return(r, c, v, 0.5), [[9.0, 22.0]], rtol=1e-6)


def test_replay_return_by_hand():
  # live = (1 - term[1:]) 0.9 = [0.9, 0], cont = (1 - last[1:]) 0.5 = [0.5, 0.5];
  # R_2 = boot_2 = 8; R_1 = 2 + 0 = 2; R_0 = 1 + 0.9 (0.5 * 4 + 0.5 * 2) = 3.7.
  r = jnp.array([[0.0, 1.0, 2.0]])
  term = jnp.array([[False, False, True]])
  last = jnp.zeros((1, 3), bool)
  boot = jnp.array([[5.0, 4.0, 8.0]])
  out = agent_lib.replay_return(r, last, term, boot, 0.9, 0.5)
  np.testing.assert_allclose(out, [[3.7, 2.0]], rtol=1e-6)
  # is_last cuts the lambda chain: R_0 = 1 + 0.9 (1 * 4 + 0 * R_1) = 4.6.
  out = agent_lib.replay_return(r, jnp.array([[False, True, False]]), term, boot, 0.9, 0.5)
  np.testing.assert_allclose(out[0, 0], 4.6, rtol=1e-6)


def test_linear_recurrence_equals_sequential_loop():
  # The associative scan against the plain backward loop, with exact zeros in the gains
  # (terminal steps and is_last cut the chain there).
  a = jax.random.normal(jax.random.PRNGKey(0), (5, 63))
  g = jax.random.uniform(jax.random.PRNGKey(1), (5, 63)) * (jax.random.uniform(
      jax.random.PRNGKey(2), (5, 63)) > 0.1)
  last = jax.random.normal(jax.random.PRNGKey(3), (5,))
  ref, nxt = np.zeros((5, 63)), np.asarray(last, np.float64)
  for t in reversed(range(63)):
    nxt = np.asarray(a[:, t], np.float64) + np.asarray(g[:, t], np.float64) * nxt
    ref[:, t] = nxt
  np.testing.assert_allclose(agent_lib.linear_recurrence(a, g, last), ref, rtol=1e-5, atol=1e-5)


def test_return_normalisation_by_hand():
  ret = jnp.arange(101.0)                      # P5 = 5, P95 = 95
  norm = agent_lib.RetNorm(jnp.zeros(()), jnp.zeros(()))
  norm = agent_lib.update_retnorm(norm, ret, 0.99, 5.0, 95.0)
  np.testing.assert_allclose([norm.lo, norm.hi], [0.05, 0.95], rtol=1e-6)
  assert float(agent_lib.retnorm_scale(norm, 1.0)) == 1.0          # the limit holds
  norm = agent_lib.update_retnorm(norm, ret, 0.99, 5.0, 95.0)
  np.testing.assert_allclose([norm.lo, norm.hi], [0.0995, 1.8905], rtol=1e-5)
  np.testing.assert_allclose(agent_lib.retnorm_scale(norm, 1.0), 1.791, rtol=1e-5)


def test_bernoulli_nll_by_hand():
  np.testing.assert_allclose(heads.bernoulli_nll(0.0, 0.5), np.log(2.0), rtol=1e-6)
  np.testing.assert_allclose(heads.bernoulli_nll(2.0, 1.0), np.log1p(np.exp(-2.0)), rtol=1e-6)


def _smoke(variant='baseline', *extra):
  """The smoke sizes with `variant`'s module kinds and widths."""
  overrides = list(extra)
  if variant != 'baseline':
    cfg = config.load(variant)
    for name in MODULES:
      mod = getattr(cfg.model, 'continue_' if name == 'continue' else name)
      overrides += [f'model.{name}.kind={mod.kind}', f'model.{name}.width={mod.width}',
                    f'model.{name}.depth={mod.depth}']
  return config.load('smoke', overrides)


def _batch(cfg, frames, b=None, t=None):
  b = b or cfg.train.batch_size
  t = (t or cfg.train.batch_length) + cfg.train.replay_context
  m = cfg.model
  batch = {k: jnp.asarray(v[:b, :t]) for k, v in frames.items()}
  batch['reward'] = batch['reward'].astype(jnp.float32)
  batch['deter'] = jnp.zeros((b, t, m.deter))
  batch['stoch'] = jnp.zeros((b, t, m.stoch, m.classes))
  return batch


@pytest.fixture(scope='module')
def smoke_agent():
  cfg = _smoke()
  agent = agent_lib.Agent(cfg, 6)
  return cfg, agent, jax.jit(agent.init_state)(jax.random.PRNGKey(0))


def test_heads_predict_zero_at_init(smoke_agent):
  cfg, agent, state = smoke_agent
  feat = jax.random.normal(jax.random.PRNGKey(1), (5, agent.feat_size))
  for name in ('reward', 'critic'):
    logits = agent.heads[name].apply({'params': state.params[name]}, feat)
    assert logits.shape == (5, cfg.model.twohot_bins)
    assert np.all(np.asarray(dists.TwoHot(logits, agent.bins).mean()) == 0.0)
  raw = agent.heads['actor'].apply({'params': state.params['actor']}, feat)
  dist = heads.actor_dist(raw, cfg.model.actor_min_std, cfg.model.actor_max_std)
  assert np.abs(np.asarray(dist.mean)).max() < 0.05            # output layer at 0.01 scale
  # Slow critic starts as a copy of the critic.
  for a, b in zip(jax.tree_util.tree_leaves(state.slow_critic),
                  jax.tree_util.tree_leaves(state.params['critic'])):
    np.testing.assert_array_equal(a, b)


def test_policy_acts_and_resets(smoke_agent):
  cfg, agent, state = smoke_agent
  carry = agent.initial_carry(3)
  image = jnp.zeros((3, 64, 64, 3), jnp.uint8)
  first = jnp.array([True, True, True])
  action, carry = jax.jit(agent.policy)(state.params, carry, image, first, jax.random.PRNGKey(2))
  assert action.shape == (3, 6) and carry.latent.deter.shape == (3, cfg.model.deter)
  np.testing.assert_array_equal(carry.prev_action, action)
  assert np.isfinite(np.asarray(action)).all()


def test_update_counts_and_moves_slow_critic(smoke_agent, walker_frames):
  cfg, agent, state = smoke_agent
  batch = _batch(cfg, walker_frames)
  update = jax.jit(agent.update)
  s1, m1, latents = update(state, batch, jax.random.PRNGKey(3))
  assert int(s1.updates) == 1 and bool(m1['opt/finite'])
  b, t = cfg.train.batch_size, cfg.train.batch_length
  assert latents.deter.shape == (b, t, cfg.model.deter)
  assert latents.stoch.shape == (b, t, cfg.model.stoch, cfg.model.classes)
  expected_terms = {'image', 'reward', 'continue', 'dyn', 'rep', 'policy', 'value', 'repval'}
  assert expected_terms <= {k.split('/')[1] for k in m1 if k.startswith('loss/')}
  scales = {'image': 1, 'reward': 1, 'continue': 1, 'dyn': 1, 'rep': 0.1, 'policy': 1,
            'value': 1, 'repval': 0.3}
  np.testing.assert_allclose(sum(s * m1[f'loss/{k}'] for k, s in scales.items()),
                             m1['loss/total'], rtol=1e-5)
  s2, _, _ = update(s1, batch, jax.random.PRNGKey(4))
  rate = cfg.ac.slow_critic_rate
  for slow1, slow2, online in zip(*(jax.tree_util.tree_leaves(x) for x in
                                    (s1.slow_critic, s2.slow_critic, s2.params['critic']))):
    np.testing.assert_allclose(slow2, (1 - rate) * slow1 + rate * online, rtol=1e-5, atol=1e-7)


def test_world_model_learns_a_fixed_batch(walker_frames):
  """On one batch of real walker frames the smoke world model's total and image losses fall
  by at least half within 200 updates."""
  cfg = _smoke()
  agent = agent_lib.Agent(cfg, 6)
  state = jax.jit(agent.init_state)(jax.random.PRNGKey(0))
  batch = _batch(cfg, walker_frames)
  update = jax.jit(agent.update)
  total, image = [], []
  # A Python loop of jitted updates: on XLA:CPU a lax.scan over whole updates runs ~15x
  # slower per update than separate calls (measured: 8 s vs 0.5 s at these sizes).
  # Stops once both losses (mean of the last 10) are at most half their first value.
  for i, key in enumerate(jax.random.split(jax.random.PRNGKey(5), 200)):
    state, metrics, _ = update(state, batch, key)
    total.append(float(metrics['loss/total']))
    image.append(float(metrics['loss/image']))
    assert np.isfinite(total[-1]), (i, total[-1])
    if i >= 10 and (np.mean(total[-10:]) <= 0.5 * total[0]
                    and np.mean(image[-10:]) <= 0.5 * image[0]):
      break
  assert np.mean(total[-10:]) <= 0.5 * total[0], (len(total), total[0], total[-10:])
  assert np.mean(image[-10:]) <= 0.5 * image[0], (len(image), image[0], image[-10:])


@pytest.mark.parametrize('variant', VARIANTS)
def test_every_variant_runs_one_update(variant, walker_frames):
  cfg = _smoke(variant, 'train.batch_size=2', 'train.batch_length=4', 'ac.imag_horizon=3',
               'run.video_every=0')             # no open-loop video: its context needs T > 5
  agent = agent_lib.Agent(cfg, 6)
  state = jax.jit(agent.init_state)(jax.random.PRNGKey(0))
  _, metrics, _ = jax.jit(agent.update)(state, _batch(cfg, walker_frames), jax.random.PRNGKey(1))
  assert bool(metrics['opt/finite']), {k: float(v) for k, v in metrics.items()}


@pytest.mark.parametrize('variant', VARIANTS)
def test_paper_parameter_counts(variant):
  """Baseline within 0.5% of the official 10,494,158; variants within 1% of Table A1."""
  target = {'baseline': 10_494_158, 'kan_vis': 10.40e6, 'fkan_vis': 10.51e6, 'kan_pred': 10.45e6,
            'fkan_pred': 10.51e6, 'kan_ac': 10.48e6, 'fkan_ac': 10.47e6}[variant]
  agent = agent_lib.Agent(config.load(variant), 6)
  counts = agent.param_counts(jax.eval_shape(agent.init_params, jax.random.PRNGKey(0)))
  total = sum(counts.values())
  assert abs(total - target) / target <= (0.005 if variant == 'baseline' else 0.01), total
  if variant == 'baseline':
    assert total == 10_494_158


def test_baseline_init_follows_the_official_fans():
  # Official DreamerV3 (embodied/jax/nets.py, Initializer + compute_fans): every kernel is a
  # truncated normal on [-2, 2] times 1.1368 / sqrt(fan_in) times the layer's outscale, where
  # fan_in multiplies all axes but the last: [in, out] -> in, conv [k, k, in, out] -> k k in,
  # block-diagonal [G, I, O] -> G I (all of the layer's inputs). The truncated normal's std is
  # 0.8796, so std = 1.1368 * 0.8796 / sqrt(fan_in) ~ 1 / sqrt(fan_in). Biases start at zero,
  # RMSNorm scales at one; reward and critic outputs at zero, the actor's at outscale 0.01.
  agent = agent_lib.Agent(config.load('baseline'), 6)
  params = jax.jit(agent.init_params)(jax.random.PRNGKey(0))
  out_scale = {'reward': 0.0, 'critic': 0.0, 'actor': 0.01, 'continue': 1.0}
  blocks = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
    names = [p.key for p in path]
    x = np.asarray(leaf, np.float64)
    if names[-1] in ('bias', 'scale'):
      assert np.all(x == (names[-1] == 'scale')), names
      continue
    assert names[-1] == 'kernel', names
    scale = out_scale.get(names[0], 1.0) if names[1] == 'out' else 1.0
    want = scale * 1.1368 * 0.8796 / np.sqrt(np.prod(x.shape[:-1]))
    if want == 0.0:
      assert np.all(x == 0.0), names
      continue
    tol = max(0.03, 3.0 / np.sqrt(2 * x.size))       # the sample std's own spread, 3 sigma
    assert abs(x.std() / want - 1.0) < tol, (names, x.shape, x.std(), want)
    if x.ndim == 3:
      blocks['/'.join(names[:-1])] = x.shape
  assert blocks == {'decoder/deter_proj': (8, 256, 128), 'rssm/core_gates': (8, 256, 768),
                    'rssm/core_hidden': (8, 1024, 256)}
  counts = agent.param_counts(params)
  assert sum(counts.values()) == 10_494_158, counts


def test_the_agents_posterior_scan_gives_the_autodiff_scans_values_and_gradients(walker_frames):
  # Agent.observe (rssm_manual.observe_manual, the hand-written backward) gives the states,
  # logits and gradients of autodiff through rssm.observe on real frames (float32 smoke sizes).
  cfg = _smoke('baseline', 'train.batch_size=2', 'train.batch_length=4', 'run.video_every=0')
  agent = agent_lib.Agent(cfg, 6)
  params = jax.jit(agent.init_params)(jax.random.PRNGKey(0))
  start, prev, obs = agent.split_context(_batch(cfg, walker_frames))
  embed = agent.encoder.apply({'params': params['encoder']}, obs['image'])
  scans = {'manual': agent.observe, 'autodiff': agent.observe_autodiff}
  out = {}
  for impl, scan in scans.items():
    def loss(p, scan=scan):
      states, post, prior, _ = scan(p, start, prev, embed, obs['is_first'], jax.random.PRNGKey(1))
      return jnp.sum(states.deter ** 2) + jnp.sum(post * prior), (states, post, prior)
    out[impl] = jax.jit(jax.value_and_grad(loss, has_aux=True))(params['rssm'])
  # float32 round-off grows with a tensor's largest entries, so the absolute tolerance scales
  # with them: a small entry of a gradient whose entries reach ~360 differs by ~1e-4.
  for r, n in zip(jax.tree_util.tree_leaves(out['autodiff']), jax.tree_util.tree_leaves(out['manual'])):
    np.testing.assert_allclose(n, r, rtol=1e-4, atol=max(1e-5, 1e-6 * float(np.abs(r).max())))
