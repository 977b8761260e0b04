"""Device replay: ring order, valid windows only, latent write-back, readiness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import replay as replay_lib

E, C, A, D, S, K = 2, 6, 2, 3, 4, 5


def _step(t):
  """Step t of both envs, its values derived from t so windows can be checked."""
  return dict(image=jnp.full((E, 8, 8, 3), t, jnp.uint8), action=jnp.full((E, A), float(t)),
              reward=jnp.full((E,), float(t)), is_first=jnp.full((E,), t % 4 == 0),
              is_last=jnp.zeros((E,), bool), is_terminal=jnp.zeros((E,), bool),
              deter=jnp.full((E, D), float(t)),
              stoch=jax.nn.one_hot(jnp.full((E, S), t % K), K))


def _filled(n):
  r = replay_lib.create(E, C, 8, A, D, S, jnp.float32)
  for t in range(n):
    r = replay_lib.add(r, _step(t))
  return r


def test_ring_overwrites_oldest_and_windows_are_contiguous():
  r = _filled(9)                                   # steps 3..8 remain
  assert int(r.count) == 9
  assert sorted(np.asarray(r.reward[0]).tolist()) == [3, 4, 5, 6, 7, 8]
  env, idx = replay_lib.sample_indices(r, jax.random.PRNGKey(0), 256, 4)
  batch = replay_lib.gather(r, env, idx, K)
  rewards = np.asarray(batch['reward'])
  assert rewards.min() >= 3 and rewards.max() <= 8
  np.testing.assert_array_equal(np.diff(rewards, axis=1), 1)   # consecutive, never across the head
  assert set(rewards[:, 0].tolist()) == {3, 4, 5}                # every valid start is drawn
  assert batch['stoch'].shape == (256, 4, S, K)
  np.testing.assert_array_equal(np.argmax(batch['stoch'], -1), (rewards[..., None] % K).repeat(S, -1))
  assert batch['image'].dtype == jnp.uint8


def test_ready_needs_a_window_and_min_steps():
  assert not bool(replay_lib.ready(_filled(3), 4, 1))
  assert bool(replay_lib.ready(_filled(4), 4, 8))
  assert not bool(replay_lib.ready(_filled(4), 4, 9))


def test_write_latents_updates_only_the_trained_steps():
  r = _filled(6)
  env = jnp.array([1])
  idx = jnp.array([[1, 2, 3, 4]])
  deter = jnp.full((1, 3, D), -7.0)
  stoch = jax.nn.one_hot(jnp.full((1, 3, S), 2), K)
  r2 = replay_lib.write_latents(r, env, idx, deter, stoch)
  got = np.asarray(r2.deter[1, :, 0])
  np.testing.assert_array_equal(got, [0, 1, -7, -7, -7, 5])       # the context step keeps its own
  np.testing.assert_array_equal(np.asarray(r2.deter[0]), np.asarray(r.deter[0]))
  assert np.all(np.asarray(r2.stoch[1, 2:5]) == 2)


def test_writing_back_the_gathered_latents_changes_nothing():
  # A non-finite update (loop._make_one_update) writes back the latents its batch read: the
  # store, bfloat16 as in a run, must come back bit for bit, repeated windows included.
  r = replay_lib.create(E, C, 8, A, D, S, jnp.bfloat16)
  for t in range(9):
    step = _step(t)
    step['deter'] = jax.random.normal(jax.random.PRNGKey(t), (E, D))
    r = replay_lib.add(r, step)
  env, idx = replay_lib.sample_indices(r, jax.random.PRNGKey(1), 16, 4)
  batch = replay_lib.gather(r, env, idx, K)
  r2 = replay_lib.write_latents(r, env, idx, batch['deter'][:, -3:], batch['stoch'][:, -3:])
  np.testing.assert_array_equal(np.asarray(r2.deter, np.float32), np.asarray(r.deter, np.float32))
  np.testing.assert_array_equal(np.asarray(r2.stoch), np.asarray(r.stoch))


def test_memory_estimate_matches_the_arrays():
  r = replay_lib.create(E, C, 8, A, D, S, jnp.bfloat16)
  actual = sum(x.nbytes for x in jax.tree_util.tree_leaves(r)) - r.count.nbytes
  assert replay_lib.nbytes(E, C, 8, A, D, S, jnp.bfloat16) == actual


def test_grow_keeps_the_data_in_order_and_continues_the_ring():
  # A replay that never wrapped (4 of 6 steps) and one that did (steps 3..8 of 9): grown to 10
  # steps, both hold the same steps in time order from position 0, windows sample only
  # stored steps, and the next add lands after the newest.
  for n, kept in ((4, list(range(4))), (9, list(range(3, 9)))):
    g = replay_lib.grow(_filled(n), 10)
    assert g.image.shape[1] == 10 and int(g.count) == len(kept)
    np.testing.assert_array_equal(np.asarray(g.reward[0, :len(kept)]), kept)
    env, idx = replay_lib.sample_indices(g, jax.random.PRNGKey(0), 64, 3)
    assert np.asarray(idx).max() < len(kept)
    g = replay_lib.add(g, _step(50))
    assert float(g.reward[0, len(kept)]) == 50.0
  with pytest.raises(ValueError, match='less than the 6 held'):
    replay_lib.grow(_filled(2), 3)
