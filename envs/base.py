"""The environment contract the training loop relies on, written once: `PixelEnv`.

A task is a Brax `Env` (`reset(key) -> State`, `step(state, action) -> State`, one world per
call, batched with `jax.vmap`) whose observation is a uint8 image [size, size, 3]. `PixelEnv`
implements reset and step around four task hooks and keeps the episode protocol of dm_env and
DreamerV3's replay:

- `state.info` holds `is_first` (the first step of an episode, reward 0), `is_last` (its last
  step), `is_terminal` (an end with no future, which a time limit is not),
  `episode_return` (the sum of rewards so far) and `episode_success` (whether the task's
  `success` held at any step of the episode so far; always False for a task without one,
  `has_success = False`), all scalars.
- The step after an `is_last` step ignores its action and returns the first state of a new
  episode: the loop never resets an environment itself.
- Episodes last `agent_steps_per_episode` agent steps unless the task ends them (`terminal`).
- Non-finite physics restarts the episode (`is_first` on the reset observation) and counts in
  `state.metrics['physics_resets']`; it never crashes nor emits a NaN observation.

A task subclasses PixelEnv, sets `action_repeat` and `episode_control_steps` and defines
`reset_data(key)`, `control_step(data, action) -> (data, reward)` (or `physics_step` whole),
`render(data) -> uint8 [size, size, 3]`, `observation_size`, `action_size`, if it has
terminal states, `terminal(data)`, and if it has a success criterion, `success(data)` with
`has_success = True`. `with_precision` and `check_options` are the checks and the
float32 matmul precision every task shares.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

# Float32 matmul precisions a task accepts (jax.default_matmul_precision's names).
MATMUL_PRECISIONS = ('highest', 'float32', 'high', 'tensorfloat32', 'default', 'bfloat16')


def check_options(matmul_precision, **positive_ints):
  """ValueError naming the option unless each of `positive_ints` is a positive integer and
  `matmul_precision` is None or one of MATMUL_PRECISIONS."""
  for name, value in positive_ints.items():
    if not isinstance(value, (int, np.integer)) or value < 1:
      raise ValueError(f'{name} must be a positive integer, got {value!r}')
  if matmul_precision is not None and matmul_precision not in MATMUL_PRECISIONS:
    raise ValueError(f'matmul_precision must be None or one of {MATMUL_PRECISIONS}, '
                     f'got {matmul_precision!r}')


def with_precision(method):
  """Traces `method` under the env's float32 matmul precision (`self.matmul_precision`; None
  leaves JAX's). The setting is read while JAX traces, so it holds inside an outer jit too. On
  Ampere and later GPUs JAX's default runs float32 products on TF32 tensor cores (10-bit
  mantissa), which the tasks' CPU parity tests never see."""
  @functools.wraps(method)
  def wrapped(self, *args, **kwargs):
    if self.matmul_precision is None:
      return method(self, *args, **kwargs)
    with jax.default_matmul_precision(self.matmul_precision):
      return method(self, *args, **kwargs)
  return wrapped


class PixelEnv(Env):
  """Reset, step and the episode protocol of a pixel-observed MJX task (module docstring)."""

  action_repeat: int                 # control steps per agent step
  episode_control_steps: int         # control steps per episode (the time limit)
  matmul_precision = None            # float32 matmul precision of the hooks (with_precision)
  has_success = False                # the task defines `success` (the loop then logs its rate)

  # -- the task's hooks --------------------------------------------------------------------

  def reset_data(self, key: jax.Array):
    """The physics state of a new episode."""
    raise NotImplementedError

  def control_step(self, data, action: jax.Array):
    """One control step of physics: (new data, its reward)."""
    raise NotImplementedError

  def physics_step(self, data, action: jax.Array):
    """`action_repeat` control steps in one scan: (new data, reward summed over them)."""
    one = lambda d, _: self.control_step(d, action)
    data, rewards = jax.lax.scan(one, data, None, length=self.action_repeat)
    return data, jnp.sum(rewards)

  def render(self, data) -> jax.Array:
    """uint8 [size, size, 3] pixels of `data`."""
    raise NotImplementedError

  def terminal(self, data) -> jax.Array:
    """Whether `data` ends the episode with no future (bool scalar); never, by default."""
    del data
    return jnp.zeros((), jnp.bool_)

  def success(self, data) -> jax.Array:
    """Whether `data` meets the task's success criterion (bool scalar); never, by default."""
    del data
    return jnp.zeros((), jnp.bool_)

  def finite(self, data) -> jax.Array:
    """Whether the physics state is finite (MJX's qpos and qvel)."""
    return jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))

  # -- the contract --------------------------------------------------------------------------

  @property
  def backend(self) -> str:
    return 'mjx'

  @property
  def agent_steps_per_episode(self) -> int:
    return self.episode_control_steps // self.action_repeat

  def reset(self, rng: jax.Array) -> State:
    rng, key = jax.random.split(rng)
    data = self.reset_data(key)
    zero = jnp.zeros((), jnp.float32)
    info = {
        'rng': rng, 'control_step': jnp.zeros((), jnp.int32),
        'is_first': jnp.ones((), jnp.bool_), 'is_last': jnp.zeros((), jnp.bool_),
        'is_terminal': jnp.zeros((), jnp.bool_), 'episode_return': zero,
        'episode_success': jnp.zeros((), jnp.bool_),
    }
    metrics = {'physics_resets': jnp.zeros((), jnp.int32)}
    return State(pipeline_state=data, obs=self.render(data), reward=zero, done=zero,
                 metrics=metrics, info=info)

  def step(self, state: State, action: jax.Array) -> State:
    rng, key = jax.random.split(state.info['rng'])
    stepped, reward = self.physics_step(state.pipeline_state, action)
    finite = self.finite(stepped)
    new_episode = state.info['is_last'] | ~finite
    data = jax.tree_util.tree_map(lambda r, s: jnp.where(new_episode, r, s),
                                  self.reset_data(key), stepped)
    reward = jnp.where(new_episode, 0.0, reward)
    control = jnp.where(new_episode, 0, state.info['control_step'] + self.action_repeat)
    is_terminal = ~new_episode & self.terminal(data)
    is_last = (control >= self.episode_control_steps) | is_terminal
    episode_return = jnp.where(new_episode, 0.0, state.info['episode_return'] + reward)
    episode_success = ~new_episode & (state.info['episode_success'] | self.success(data))
    info = dict(state.info, rng=rng, control_step=control, is_first=new_episode,
                is_last=is_last, is_terminal=is_terminal, episode_return=episode_return,
                episode_success=episode_success)
    metrics = dict(state.metrics, physics_resets=state.metrics['physics_resets']
                   + (~finite).astype(jnp.int32))
    return state.replace(pipeline_state=data, obs=self.render(data), reward=reward,
                         done=is_last.astype(jnp.float32), metrics=metrics, info=info)
