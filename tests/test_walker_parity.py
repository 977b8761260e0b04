"""The MJX walker against dm_control's walker: rewards, dynamics and the reset distribution."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import envs

dm_suite = pytest.importorskip('dm_control.suite')

NUM_ENVS, NUM_STEPS = 8, 26          # 8 x 25 = 200 compared states


@pytest.fixture(scope='module')
def rollout():
  """Random-action rollout of our env (action_repeat=1): states, actions, rewards."""
  env = envs.make('walker_walk', action_repeat=1, image_size=16)
  reset = jax.jit(jax.vmap(env.reset))
  step = jax.jit(jax.vmap(env.step))
  state = reset(jax.random.split(jax.random.PRNGKey(0), NUM_ENVS))
  rng = np.random.default_rng(0)
  records = []
  for _ in range(NUM_STEPS):
    action = rng.uniform(-1, 1, (NUM_ENVS, env.action_size)).astype(np.float32)
    data = state.pipeline_state
    records.append(dict(qpos=np.asarray(data.qpos, np.float64), qvel=np.asarray(data.qvel, np.float64),
                        warm=np.asarray(data.qacc_warmstart, np.float64),
                        reward=np.asarray(state.reward), first=np.asarray(state.info['is_first']),
                        action=action))
    state = step(state, jnp.asarray(action))
  return env, records


def _dm_env():
  return dm_suite.load('walker', 'walk', task_kwargs={'random': 0})


def _set_state(physics, qpos, qvel, warm=None):
  with physics.reset_context():
    physics.data.qpos[:] = qpos
    physics.data.qvel[:] = qvel
  if warm is not None:
    physics.data.qacc_warmstart[:] = warm


def test_reward_matches_dm_control(rollout):
  env, records = rollout
  dm = _dm_env()
  errors = []
  for rec in records[1:]:            # records[0] is the reset (reward 0 by convention)
    for i in range(NUM_ENVS):
      if rec['first'][i]:
        continue
      _set_state(dm.physics, rec['qpos'][i], rec['qvel'][i])
      errors.append(abs(dm.task.get_reward(dm.physics) - rec['reward'][i]))
  assert len(errors) >= 200
  assert max(errors) <= 1e-5, f'max reward error {max(errors):.2e}'


def test_one_control_step_matches_dm_control(rollout):
  env, records = rollout
  dm = _dm_env()
  diffs = []
  for t in range(len(records) - 1):
    for i in range(NUM_ENVS):
      if records[t + 1]['first'][i]:
        continue
      rec = records[t]
      _set_state(dm.physics, rec['qpos'][i], rec['qvel'][i], rec['warm'][i])
      dm.physics.set_control(rec['action'][i])
      dm.physics.step(env.n_substeps)
      diffs.append(np.abs(dm.physics.data.qpos - records[t + 1]['qpos'][i]).max())
  diffs = np.array(diffs)
  quantiles = np.quantile(diffs, [0.5, 0.9, 0.99, 1.0])
  print(f'max |qpos diff| after one control step over {len(diffs)} states: '
        f'median {quantiles[0]:.2e}, p90 {quantiles[1]:.2e}, p99 {quantiles[2]:.2e}, max {quantiles[3]:.2e}')
  assert len(diffs) >= 200
  assert quantiles[0] <= 1e-3


def test_reset_distribution_matches_dm_control():
  env = envs.make('walker_walk')
  keys = jax.random.split(jax.random.PRNGKey(1), 2000)
  data = jax.jit(jax.vmap(env.reset_data))(keys)
  ours = np.asarray(data.qpos)
  assert np.all(np.asarray(data.qvel) == 0)
  dm = _dm_env()
  ref = []
  for _ in range(300):
    dm.reset()
    ref.append(dm.physics.data.qpos.copy())
  ref = np.array(ref)
  model = env.mj_model
  for j in range(model.njnt):
    adr = model.jnt_qposadr[j]
    name = model.joint(j).name
    if model.jnt_limited[j]:
      lo, hi = model.jnt_range[j]
      assert ours[:, adr].min() >= lo - 1e-6 and ours[:, adr].max() <= hi + 1e-6, name
    elif model.jnt_type[j] == 3:     # unlimited hinge: the torso pitch
      assert ours[:, adr].min() >= -np.pi and ours[:, adr].max() <= np.pi
      assert ours[:, adr].min() < -3.0 and ours[:, adr].max() > 3.0
    else:                            # root slides are not randomised
      assert np.all(ours[:, adr] == 0) and np.all(ref[:, adr] == 0), name
      continue
    p = stats.ks_2samp(ours[:, adr], ref[:, adr]).pvalue
    assert p > 1e-3, f'{name}: reset distribution differs from dm_control (KS p={p:.1e})'


def test_episode_flags_and_autoreset():
  env = envs.make('walker_walk', image_size=8, action_repeat=250)   # 4 agent steps per episode
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  step = jax.jit(env.step)
  assert bool(state.info['is_first']) and float(state.reward) == 0
  flags = []
  for _ in range(6):
    state = step(state, jnp.zeros(env.action_size))
    flags.append((bool(state.info['is_first']), bool(state.info['is_last']),
                  bool(state.info['is_terminal'])))
  # steps 1-3 inside the episode, step 4 hits the time limit, step 5 starts a new one.
  assert flags == [(False, False, False)] * 3 + [(False, True, False), (True, False, False),
                                                 (False, False, False)]
  assert state.obs.dtype == jnp.uint8 and state.obs.shape == (8, 8, 3)


def test_nonfinite_physics_resets_and_is_counted():
  env = envs.make('walker_walk', image_size=8)
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  bad = state.pipeline_state.replace(qvel=state.pipeline_state.qvel.at[0].set(jnp.nan))
  state = jax.jit(env.step)(state.replace(pipeline_state=bad), jnp.zeros(env.action_size))
  assert int(state.metrics['physics_resets']) == 1
  assert bool(state.info['is_first']) and float(state.reward) == 0
  assert np.all(np.isfinite(np.asarray(state.pipeline_state.qpos)))


def test_make_errors():
  with pytest.raises(ValueError, match='walker_walk'):
    envs.make('walker_fly')
  with pytest.raises(TypeError, match='action_repeats'):
    envs.make('walker_walk', action_repeats=2)
  with pytest.raises(ValueError, match='action_repeat'):
    envs.make('walker_walk', action_repeat=0)
  with pytest.raises(ValueError, match='camera'):
    envs.make('walker_walk', camera='top')
  with pytest.raises(ValueError, match='matmul_precision'):
    envs.make('walker_walk', matmul_precision='tf32')


def _dots(env, state):
  """The dot_general equations of one traced env step, as text."""
  jaxpr = str(jax.make_jaxpr(lambda s: env.step(s, jnp.zeros(env.action_size)))(state))
  return re.findall(r'dot_general\[(.*?)\n\s*\]', jaxpr, re.S)


def test_env_matmuls_are_float32_on_every_device():
  """Every matmul of a step (physics, reward, pixels) is traced at HIGHEST precision, which
  keeps GPUs off TF32; matmul_precision=None leaves JAX's default."""
  env = envs.make('walker_walk', image_size=8)
  state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))   # shapes suffice for tracing
  highest = _dots(env, state)
  assert len(highest) > 50 and all('Precision.HIGHEST' in d for d in highest)
  default = _dots(envs.make('walker_walk', image_size=8, matmul_precision=None), state)
  assert len(default) == len(highest) and not any('HIGHEST' in d for d in default)
