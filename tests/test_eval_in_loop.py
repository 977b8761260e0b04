"""impl.eval_in_loop's evaluation slots (loop.EvalSlots) against loop.make_evaluate on a toy
task: the same episodes, keys, returns, successes and frames, whether a slot is stepped with
the training environments or drained alone, whatever else runs beside it, and across a
checkpoint taken while both slots are in flight (a run stopped and resumed mid-evaluation)."""

import jax
import jax.numpy as jnp
import numpy as np

from mjx_kandreamer import checkpoint, loop
from tests.test_env_contract import Reach


class _Noisy:
  """A policy that reads its parameters, observation, carry and key: action = w * pixel / 255
  + noise(key) + 0.01 * steps so far (the carry)."""

  def initial_carry(self, n):
    return jnp.zeros((n,))

  def policy(self, params, carry, obs, is_first, key):
    noise = 0.05 * jax.random.normal(key, (obs.shape[0], 1))
    pixel = obs[:, 0, 0, :1].astype(jnp.float32) / 255.0
    action = params['w'] * pixel + noise + 0.01 * carry[:, None] + params['b']
    return action, jnp.where(is_first, 0.0, carry) + 1.0


def _saved_and_restored(tmp_path, tree, host: dict):
  """(tree, host) after a Checkpointer round trip into a zeroed template of the same structure,
  as train.py's resume restores the state and its host counters."""
  ckpt = checkpoint.Checkpointer(str(tmp_path), keep=1)
  ckpt.save(1, tree, host)
  template = jax.tree_util.tree_map(jnp.zeros_like, tree)
  restored, meta, step = ckpt.restore(template)
  ckpt.close()
  assert step == 1
  return restored, meta


def test_slots_play_make_evaluates_episodes_beside_training_envs_and_when_drained(tmp_path):
  agent, env, n_eval = _Noisy(), Reach(), 3
  steps = env.agent_steps_per_episode
  params = [{'w': jnp.array(0.5), 'b': jnp.array(0.08)},
            {'w': jnp.array(-0.2), 'b': jnp.array(0.12)}]
  keys = [jax.random.PRNGKey(7), jax.random.PRNGKey(8)]
  evaluate = jax.jit(loop.make_evaluate(agent, env, n_eval, record=loop.video_frame))
  want = [evaluate(p, k) for p, k in zip(params, keys)]
  assert len({float(w[0].sum()) for w in want}) == 2          # the two evaluations differ

  start = jax.jit(loop.make_eval_start(agent, env, n_eval))
  step_env = jax.vmap(env.step)
  train_state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), 5))
  ev = loop.idle_eval_slots(agent, env, params[0], 2, n_eval, jax.random.PRNGKey(2))

  @jax.jit
  def one(train_state, ev):
    return loop.step_with_evaluation(agent, step_env, train_state, jnp.full((5, 1), 0.3), ev)

  ev = start(ev, params[0], 0, keys[0])            # slot 0 starts; two steps later slot 1
  alone = train_state
  for i in range(steps + 1):
    alone = jax.jit(step_env)(alone, jnp.full((5, 1), 0.3))
    if i == 2:
      ev = start(ev, params[1], 1, keys[1])
    if i == steps // 2:          # stopped and resumed here, both evaluations half played
      host = {'eval_slots': [[80, 1], [160, 2]], 'evals': 2}
      (train_state, ev), meta = _saved_and_restored(tmp_path, (train_state, ev), host)
      assert meta == host
    train_state, ev = one(train_state, ev)
  # Slot 0 ran its whole episode beside the training envs; slot 1 is one step short.
  assert not bool(ev.running[0].any()) and bool(ev.running[1].all())
  ev = jax.jit(loop.make_eval_drain(agent, env))(ev)
  assert not bool(ev.running.any()) and list(np.asarray(ev.t)) == [steps, steps]
  for s, (returns, success, frames) in enumerate(want):
    np.testing.assert_array_equal(ev.returns[s], returns)
    np.testing.assert_array_equal(ev.success[s], success)
    np.testing.assert_array_equal(ev.frames[s, :steps], frames)
  # The training envs stepped as they do alone.
  for got, ref in zip(jax.tree_util.tree_leaves(train_state), jax.tree_util.tree_leaves(alone)):
    np.testing.assert_array_equal(got, ref)
