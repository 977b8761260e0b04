"""Data parallelism (mjx_kandreamer/parallel.py): shardings and size checks. train.py on two
forced CPU devices against the one-device run: tests/test_train.py."""

import os
import subprocess
import sys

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


_SLOTS_ON_A_MESH = """
import jax
import envs
from mjx_kandreamer import config, loop, parallel, preflight, trainer
from mjx_kandreamer.agent import Agent
cfg = config.load('smoke', ['impl.eval_in_loop=true'])
env = trainer.make_env(cfg)
agent = Agent(cfg, env.action_size)
seeds = parallel.Seeds([0, 1])
slots = preflight.eval_slots(cfg, env.agent_steps_per_episode)
init = seeds.batched(lambda k: loop.init_state(agent, env, cfg, 20, k, slots))
placement = parallel.Placement(cfg, seeds, init)
state = placement.init(init, seeds.k_init)
start, drain = trainer.eval_programs(cfg, agent, env, seeds,
                                     placement.shardings.evaluation)
ev = start(state.evaluation, state.agent.params, 0, seeds.fold_in(seeds.k_eval, 0))
want = jax.tree_util.tree_leaves(placement.shardings.evaluation)
print(sum(not a.sharding.is_equivalent_to(w, a.ndim)
          for a, w in zip(jax.tree_util.tree_leaves(ev), want)))
"""


def test_eval_slots_keep_the_states_sharding_on_a_mesh():
  # --seeds 2 on two devices: a started evaluation comes back split along the seed axis, as
  # the training call's in_shardings expect (XLA otherwise returns MJX's empty fields whole).
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  flags = '--xla_backend_optimization_level=0 --xla_force_host_platform_device_count=2'
  env = dict(os.environ, JAX_PLATFORMS='cpu', PYTHONPATH=root, XLA_FLAGS=flags)
  out = subprocess.run([sys.executable, '-c', _SLOTS_ON_A_MESH], capture_output=True, text=True,
                       env=env, timeout=900)
  assert out.returncode == 0, out.stderr[-3000:]
  assert out.stdout.split()[-1] == '0'
