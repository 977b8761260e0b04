"""Data parallelism (mjx_kandreamer/parallel.py): shardings and size checks. train.py on two
forced CPU devices against the one-device run: tests/test_train.py."""

import jax
import pytest
from jax.sharding import PartitionSpec as P

from mjx_kandreamer import config, parallel


def test_state_shardings_split_env_axis_and_replicate_the_rest():
  from mjx_kandreamer import loop
  from mjx_kandreamer.agent import Agent
  from mjx_kandreamer import trainer
  cfg = config.load('smoke')
  env = trainer.make_env(cfg)
  agent = Agent(cfg, env.action_size)
  shapes = jax.eval_shape(lambda k: loop.init_state(agent, env, cfg, 20, k), jax.random.PRNGKey(0))
  sh = parallel.state_shardings(shapes, parallel.make_mesh(), cfg.train.num_envs)
  assert sh.replay.image.spec == P('data') and sh.replay.count.spec == P()
  assert sh.carry.latent.deter.spec == P('data') and sh.env_state.obs.spec == P('data')
  assert all(s.spec == P() for s in jax.tree_util.tree_leaves(sh.agent))
  assert sh.rng.spec == sh.credit.spec == P()
  seeds = parallel.state_shardings(jax.eval_shape(jax.vmap(lambda k: loop.init_state(
      agent, env, cfg, 20, k)), jax.random.split(jax.random.PRNGKey(0), 2)), parallel.make_mesh(),
      cfg.train.num_envs, seeds=2)
  assert all(s.spec == P('data') for s in jax.tree_util.tree_leaves(seeds.agent.params))


def test_sizes_the_mesh_cannot_split_name_the_key():
  cfg = config.load('smoke', ['train.num_envs=3'])
  with pytest.raises(ValueError, match=r'train.num_envs \(3\)'):
    parallel.check_divisible(cfg, 2)
  cfg = config.load('smoke', ['train.batch_size=3'])
  with pytest.raises(ValueError, match=r'train.batch_size \(3\)'):
    parallel.check_divisible(cfg, 2)
  with pytest.raises(ValueError, match='--seeds 3'):
    parallel.check_divisible(config.load('smoke'), 2, seeds=3)
  parallel.check_divisible(cfg, 1)                      # one device: anything goes
