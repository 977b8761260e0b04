"""Replay on the device: one ring buffer per environment, uniform sequence sampling, latent
write-back (DreamerV3's replay context). A plain pytree, so it jits, scans and checkpoints.

Layout: every field is [E, C, ...] for E environments of capacity C steps each. Step t of env e
holds the observation at t and what came with it: image (uint8), action (taken at t), reward
(received on arriving at t), is_first / is_last / is_terminal, and the policy's latent after
observing t (deter in `latent_dtype`, stoch as int8 class indices). All environments step in
lockstep, so one write counter serves them all.

Sampling draws B sequences of L = T + K steps uniformly over all (env, start) pairs whose window
lies inside the stored data; windows may cross episode boundaries (is_first resets the RSSM).

Left out of the official replay (embodied's `Replay(online=True)`, on in its default config):
each environment's newest non-overlapping window, one per L steps, jumps the queue once. At the
baseline's rates (16 envs, 0.5 updates of 16 sequences per agent step, L = 65) that is 1 in
520 sampled sequences, about 0.2%.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Replay(NamedTuple):
  image: jax.Array        # [E, C, H, W, 3] uint8
  action: jax.Array       # [E, C, A] float32
  reward: jax.Array       # [E, C] float32
  is_first: jax.Array     # [E, C] bool
  is_last: jax.Array
  is_terminal: jax.Array
  deter: jax.Array        # [E, C, D] latent_dtype
  stoch: jax.Array        # [E, C, S] int8 class indices
  count: jax.Array        # [] int32: steps written per environment (not wrapped)


def field_shapes(num_envs, capacity, image_size, action_size, deter, stoch, latent_dtype):
  e, c = num_envs, capacity
  return {
      'image': ((e, c, image_size, image_size, 3), jnp.uint8),
      'action': ((e, c, action_size), jnp.float32),
      'reward': ((e, c), jnp.float32),
      'is_first': ((e, c), jnp.bool_), 'is_last': ((e, c), jnp.bool_),
      'is_terminal': ((e, c), jnp.bool_),
      'deter': ((e, c, deter), latent_dtype),
      'stoch': ((e, c, stoch), jnp.int8),
  }


def nbytes(num_envs, capacity, image_size, action_size, deter, stoch, latent_dtype) -> int:
  shapes = field_shapes(num_envs, capacity, image_size, action_size, deter, stoch, latent_dtype)
  return int(sum(np.prod(s) * np.dtype(d).itemsize for s, d in shapes.values()))


def create(num_envs, capacity, image_size, action_size, deter, stoch,
           latent_dtype=jnp.bfloat16) -> Replay:
  shapes = field_shapes(num_envs, capacity, image_size, action_size, deter, stoch, latent_dtype)
  return Replay(**{k: jnp.zeros(s, d) for k, (s, d) in shapes.items()},
                count=jnp.zeros((), jnp.int32))


def capacity_of(replay: Replay) -> int:
  return replay.image.shape[1]


def grow(replay: Replay, capacity: int) -> Replay:
  """The replay with room for `capacity` steps per environment and its data kept in order:
  a ring that wrapped is unrolled (the oldest step moved to position 0), the new room follows
  the newest step. A resumed run that trains longer than the first run asked for grows its
  replay this way up to train.replay_capacity."""
  c = capacity_of(replay)
  if capacity < c:
    raise ValueError(f'replay.grow: {capacity} steps per environment is less than the {c} held')
  shift = jnp.where(replay.count > c, replay.count % c, 0)

  def one(x):
    pad = [(0, 0)] * x.ndim
    pad[1] = (0, capacity - c)
    return jnp.pad(jnp.roll(x, -shift, axis=1), pad)

  return Replay(**{k: one(getattr(replay, k)) for k in Replay._fields if k != 'count'},
                count=jnp.minimum(replay.count, c))


def add(replay: Replay, step: dict) -> Replay:
  """Writes one step of every environment: step[k] is [E, ...]; stoch is one-hot [E, S, C]."""
  pos = replay.count % capacity_of(replay)
  values = dict(step)
  values['stoch'] = jnp.argmax(step['stoch'], -1).astype(jnp.int8)
  new = {k: getattr(replay, k).at[:, pos].set(values[k].astype(getattr(replay, k).dtype))
         for k in Replay._fields if k != 'count'}
  return Replay(**new, count=replay.count + 1)


def num_valid_starts(replay: Replay, length: int):
  return jnp.maximum(0, jnp.minimum(replay.count, capacity_of(replay)) - length + 1)


def ready(replay: Replay, length: int, min_steps: int):
  """Enough data: a full window per env and `min_steps` steps over all environments."""
  e = replay.image.shape[0]
  return (num_valid_starts(replay, length) > 0) & (replay.count * e >= min_steps)


def sample_indices(replay: Replay, key, batch: int, length: int):
  """(env [B], physical time indices [B, L]) of uniformly drawn windows."""
  e, c = replay.image.shape[:2]
  k_env, k_start = jax.random.split(key)
  env = jax.random.randint(k_env, (batch,), 0, e)
  n = num_valid_starts(replay, length)
  oldest = jnp.maximum(0, replay.count - c)
  start = oldest + jax.random.randint(k_start, (batch,), 0, jnp.maximum(n, 1))
  return env, (start[:, None] + jnp.arange(length)) % c


def gather(replay: Replay, env, idx, classes: int) -> dict:
  """The batch-major sequences [B, L, ...] the agent trains on (stoch back to one-hot)."""
  take = lambda x: x[env[:, None], idx]
  batch = {k: take(getattr(replay, k)) for k in Replay._fields if k != 'count'}
  batch['stoch'] = jax.nn.one_hot(batch['stoch'].astype(jnp.int32), classes, dtype=jnp.float32)
  batch['deter'] = batch['deter'].astype(jnp.float32)
  return batch


def write_latents(replay: Replay, env, idx, deter, stoch) -> Replay:
  """Stores fresh posterior latents [B, T, ...] at the last T steps of the sampled windows."""
  t = deter.shape[1]
  idx = idx[:, -t:]
  rows = env[:, None]
  new_deter = replay.deter.at[rows, idx].set(deter.astype(replay.deter.dtype))
  new_stoch = replay.stoch.at[rows, idx].set(jnp.argmax(stoch, -1).astype(jnp.int8))
  return replay._replace(deter=new_deter, stoch=new_stoch)
