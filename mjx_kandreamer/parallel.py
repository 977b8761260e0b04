"""Data parallelism over the visible devices with jax.sharding (GSPMD).

One agent, its environments and replay split over a 1-D mesh ('data'): every leaf of the
TrainState whose leading axis is the environment axis (replay fields, environment states,
the policy's recurrent carry) is sharded along it, everything else (parameters, optimizer
state, RNG, counters) is replicated. Inside the update the sampled batch is constrained to
be split along B, so each device runs the world model and imagination on B / n sequences and
XLA inserts the gradient all-reduce. The program's meaning does not change: the same keys
draw the same windows as on one device, so results agree within float tolerance
(tests/test_parallel.py). With `--seeds K` the seed axis is split instead.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = 'data'


def make_mesh(devices=None) -> Mesh:
  devices = jax.devices() if devices is None else devices
  return Mesh(np.array(devices), (AXIS,))


def check_divisible(cfg, n_devices: int, seeds: int = 1) -> None:
  """Clear errors, naming the config key, for sizes the mesh cannot split."""
  if n_devices <= 1:
    return
  if seeds > 1:
    if seeds % n_devices:
      raise ValueError(f'--seeds {seeds} must be divisible by the {n_devices} visible devices '
                       '(or limit them with CUDA_VISIBLE_DEVICES)')
    return
  for key in ('num_envs', 'batch_size'):
    value = getattr(cfg.train, key)
    if value % n_devices:
      raise ValueError(f'train.{key} ({value}) must be divisible by the {n_devices} visible '
                       'devices for data parallelism (or limit them with CUDA_VISIBLE_DEVICES)')


def state_shardings(state, mesh: Mesh, num_envs: int, seeds: int = 1):
  """A NamedSharding per TrainState leaf: the environment (or seed) axis split, the rest
  replicated."""
  split, whole = NamedSharding(mesh, P(AXIS)), NamedSharding(mesh, P())
  if seeds > 1:
    return jax.tree_util.tree_map(lambda x: split if np.ndim(x) else whole, state)
  per_env = lambda tree: jax.tree_util.tree_map(
      lambda x: split if np.ndim(x) and np.shape(x)[0] == num_envs else whole, tree)
  return state._replace(
      agent=jax.tree_util.tree_map(lambda _: whole, state.agent),
      replay=per_env(state.replay), env_state=per_env(state.env_state), carry=per_env(state.carry),
      rng=whole, credit=whole, agent_steps=whole, nonfinite=whole)


def batch_constraint(mesh: Mesh):
  """tree -> tree with every [B, ...] array constrained to be split along B."""
  split = NamedSharding(mesh, P(AXIS))
  return lambda tree: jax.tree_util.tree_map(
      lambda x: jax.lax.with_sharding_constraint(x, split), tree)


def replicated(mesh: Mesh):
  return NamedSharding(mesh, P())
