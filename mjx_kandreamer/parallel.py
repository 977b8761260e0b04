"""Data parallelism over the visible devices with jax.sharding (GSPMD).

One agent, its environments and replay split over a 1-D mesh ('data'): every leaf of the
TrainState whose leading axis is the environment axis (replay fields, environment states,
the policy's recurrent carry) is sharded along it, everything else (parameters, optimizer
state, RNG, counters, the evaluations in flight) is replicated. Inside the update the sampled
batch is constrained to be split along B, so each device runs the world model and imagination
on B / n sequences and XLA inserts the gradient all-reduce. The program's meaning does not
change: the same keys draw the same windows as on one device, so results agree within float
tolerance (tests/test_parallel.py). With `--seeds K` the seed axis is split instead.

`Seeds` runs K independent seeds in one program (vmapped over a leading seed axis) and
`Placement` puts a run's state on one device or the mesh.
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
      rng=whole, credit=whole, agent_steps=whole, nonfinite=whole,
      evaluation=jax.tree_util.tree_map(lambda _: whole, state.evaluation))


def batch_constraint(mesh: Mesh):
  """tree -> tree with every [B, ...] array constrained to be split along B."""
  split = NamedSharding(mesh, P(AXIS))
  return lambda tree: jax.tree_util.tree_map(
      lambda x: jax.lax.with_sharding_constraint(x, split), tree)


def replicated(mesh: Mesh):
  return NamedSharding(mesh, P())


class Seeds:
  """How one program runs K independent seeds: with K > 1 the functions are vmapped over a
  leading seed axis of the state, the keys and the results; with K = 1 they run as written
  (the program the benchmarks measure)."""

  def __init__(self, ids):
    self.ids, self.n = list(ids), len(ids)
    many = self.n > 1
    self.batched = jax.vmap if many else (lambda f: f)
    self.fold_in = jax.vmap(jax.random.fold_in, (0, None)) if many else jax.random.fold_in
    keys = jax.vmap(lambda s: jax.random.split(jax.random.PRNGKey(s)))(jax.numpy.array(self.ids))
    self.k_init, self.k_eval = (keys[:, 0], keys[:, 1]) if many else (keys[0, 0], keys[0, 1])

  def split(self, x) -> list:
    """A result with the seed axis (or a single seed's) as one numpy value per seed."""
    return list(np.asarray(x)) if self.n > 1 else [np.asarray(x)]

  def first(self, tree):
    return jax.tree_util.tree_map(lambda x: x[0], tree) if self.n > 1 else tree

  def sums(self, sums: dict) -> list:
    return [{k: v[i] for k, v in sums.items()} for i in range(self.n)] if self.n > 1 else [sums]


class Placement:
  """Where the state lives: one device (every field None), or sharded over a mesh of all of
  them: the state's shardings, the batch constraint and the jit placements. ValueError
  (check_divisible) where the sizes do not split over the devices."""

  def __init__(self, cfg, seeds: Seeds, init):
    n_dev = jax.device_count()
    check_divisible(cfg, n_dev, seeds.n)
    self.mesh = make_mesh() if n_dev > 1 else None
    self.shardings = self.constrain = None
    self.train_jit, self.update_jit = {}, {}
    if self.mesh is not None:
      self.shardings = state_shardings(jax.eval_shape(init, seeds.k_init), self.mesh,
                                       cfg.train.num_envs, seeds.n)
      self.constrain = batch_constraint(self.mesh) if seeds.n == 1 else None
      # The state keeps its sharding across calls; the metric sums come back whole.
      out = (self.shardings, replicated(self.mesh))
      self.train_jit = dict(in_shardings=(self.shardings,), out_shardings=out)
      self.update_jit = dict(in_shardings=out, out_shardings=out)

  def init(self, init, key):
    if self.mesh is None:
      return jax.jit(init)(key)
    return jax.jit(init, out_shardings=self.shardings)(key)

  def put(self, state):
    return state if self.mesh is None else jax.device_put(state, self.shardings)
