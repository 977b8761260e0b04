"""envs/base.py's episode protocol on a toy task: time limit, terminal states, auto-reset,
returns and non-finite physics, the contract the training loop relies on."""

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs.base import PixelEnv
from mjx_kandreamer import loop


@flax.struct.dataclass
class _Data:
  qpos: jax.Array
  qvel: jax.Array


class Line(PixelEnv):
  """A point on a line: the action moves it, reward = the action; it ends (terminal) past 3.
  A reset puts it at 0; an action of 100 makes the physics non-finite."""
  action_repeat = 2
  episode_control_steps = 8            # 4 agent steps

  @property
  def observation_size(self):
    return (2, 2, 3)

  @property
  def action_size(self):
    return 1

  def reset_data(self, key):
    del key
    return _Data(jnp.zeros(1), jnp.zeros(1))

  def physics_step(self, data, action):
    a = action[0]
    qpos = jnp.where(a >= 100.0, jnp.nan, data.qpos + self.action_repeat * a)
    return _Data(qpos, data.qvel), self.action_repeat * a

  def render(self, data):
    return jnp.full((2, 2, 3), jnp.clip(data.qpos[0] * 10.0, 0.0, 255.0)).astype(jnp.uint8)

  def terminal(self, data):
    return data.qpos[0] > 3.0


def _run(env, actions):
  state = env.reset(jax.random.PRNGKey(0))
  rows = [state]
  step = jax.jit(env.step)
  for a in actions:
    state = step(state, jnp.array([a], jnp.float32))
    rows.append(state)
  flag = lambda s, k: bool(s.info[k])
  return [(flag(s, 'is_first'), flag(s, 'is_last'), flag(s, 'is_terminal'), float(s.reward),
           float(s.info['episode_return'])) for s in rows], rows


def test_time_limit_ends_an_episode_and_the_next_step_resets():
  env = Line()
  assert env.agent_steps_per_episode == 4
  got, rows = _run(env, [0.1] * 5)
  # reset, 4 steps (the 4th is_last, not terminal), then the next step starts over.
  assert [g[:3] for g in got] == [(True, False, False)] + [(False, False, False)] * 3 + [
      (False, True, False), (True, False, False)]
  np.testing.assert_allclose([g[4] for g in got], [0, 0.2, 0.4, 0.6, 0.8, 0], atol=1e-6)
  assert got[-1][3] == 0.0                           # the reset step's action is ignored
  assert rows[-1].obs.dtype == jnp.uint8


def test_terminal_state_is_last_and_terminal():
  got, _ = _run(Line(), [1.0, 1.0, 0.5])
  assert got[2][:3] == (False, True, True)           # qpos 4 > 3 after the second step
  assert got[3][:3] == (True, False, False)          # then a new episode, reward 0
  assert got[3][3] == 0.0 and got[2][4] == 4.0


def test_non_finite_physics_restarts_and_counts():
  _, rows = _run(Line(), [0.1, 100.0, 0.1])
  assert bool(rows[2].info['is_first']) and int(rows[2].metrics['physics_resets']) == 1
  assert np.all(np.isfinite(np.asarray(rows[2].pipeline_state.qpos)))
  assert float(rows[2].reward) == 0.0 and not bool(rows[2].info['is_terminal'])
  assert int(rows[3].metrics['physics_resets']) == 1


class Reach(Line):
  """Line with a success criterion: the point at 0.3 or past it."""
  has_success = True

  def success(self, data):
    return data.qpos[0] >= 0.3

  def terminal(self, data):
    return jnp.zeros((), jnp.bool_)


def test_episode_success_is_success_at_any_step_and_resets_with_the_episode():
  # 0.2, 0.4 (success), 0.2 (back below): the episode stays a success; the next one starts
  # over. A task without a criterion never succeeds.
  _, rows = _run(Reach(), [0.1, 0.1, -0.1, 0.0, 0.0])
  assert [bool(s.info['episode_success']) for s in rows] == [False, False, True, True, True,
                                                               False]
  _, rows = _run(Line(), [0.5] * 3)
  assert not Line.has_success and not any(bool(s.info['episode_success']) for s in rows)


class _Constant:
  """A stand-in for the agent's policy: the same action at every step, no state."""

  def __init__(self, action):
    self.action = action

  def initial_carry(self, n):
    return jnp.zeros((n,))

  def policy(self, params, carry, obs, is_first, key):
    return jnp.full((obs.shape[0], 1), self.action), carry


def test_evaluation_counts_one_episode_even_when_a_terminal_ends_it_early():
  # Action 1: +2 a step, terminal at qpos 4 after two of the time limit's four steps; the
  # auto-reset's next episode (reward 2 at its first step) is not counted.
  returns, success, (frames, qpos) = jax.jit(loop.make_evaluate(
      _Constant(1.0), Line(), 3, record=lambda s: (loop.video_frame(s), s.pipeline_state.qpos)))(
          None, jax.random.PRNGKey(0))
  np.testing.assert_allclose(returns, [4.0] * 3)
  assert frames.shape == (4, 2, 2, 3) and not bool(success.any())
  # `record` sees the state each step acts on: the reset's, then each step's, then the
  # auto-reset's next episode (qpos back to 0 after the terminal at 4).
  np.testing.assert_array_equal(np.asarray(qpos)[..., 0], [[0.0] * 3, [2.0] * 3, [4.0] * 3, [0.0] * 3])
  # Without a terminal the whole time limit counts; success is the episode's, at its end.
  returns, success, _ = jax.jit(loop.make_evaluate(_Constant(0.1), Reach(), 2))(
      None, jax.random.PRNGKey(0))
  np.testing.assert_allclose(returns, [0.8] * 2, atol=1e-6)
  assert bool(success.all())
