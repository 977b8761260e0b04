"""The environment contract the training loop relies on, written once: `PixelEnv`.

A task is a Brax `Env` (`reset(key) -> State`, `step(state, action) -> State`, one world per
call, batched with `jax.vmap`) whose observation is a uint8 image [size, size, 3]. `PixelEnv`
implements reset and step around four task hooks and keeps the episode protocol of dm_env and
DreamerV3's replay:

- `state.info` holds `is_first` (the first step of an episode, reward 0), `is_last` (its last
  step), `is_terminal` (an end with no future, which a time limit is not) and
  `episode_return` (the sum of rewards so far), all scalars.
- The step after an `is_last` step ignores its action and returns the first state of a new
  episode: the loop never resets an environment itself.
- Episodes last `agent_steps_per_episode` agent steps unless the task ends them (`terminal`).
- Non-finite physics restarts the episode (`is_first` on the reset observation) and counts in
  `state.metrics['physics_resets']`; it never crashes nor emits a NaN observation.

A task subclasses PixelEnv, sets `action_repeat` and `episode_control_steps` and defines
`reset_data(key)`, `physics_step(data, action) -> (data, reward summed over action_repeat)`,
`render(data) -> uint8 [size, size, 3]`, `observation_size`, `action_size` and, if it has
terminal states, `terminal(data)`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State


class PixelEnv(Env):
  """Reset, step and the episode protocol of a pixel-observed MJX task (module docstring)."""

  action_repeat: int                 # control steps per agent step
  episode_control_steps: int         # control steps per episode (the time limit)

  # -- the task's hooks --------------------------------------------------------------------

  def reset_data(self, key: jax.Array):
    """The physics state of a new episode."""
    raise NotImplementedError

  def physics_step(self, data, action: jax.Array):
    """`action_repeat` control steps: (new data, reward summed over them)."""
    raise NotImplementedError

  def render(self, data) -> jax.Array:
    """uint8 [size, size, 3] pixels of `data`."""
    raise NotImplementedError

  def terminal(self, data) -> jax.Array:
    """Whether `data` ends the episode with no future (bool scalar); never, by default."""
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
    info = dict(state.info, rng=rng, control_step=control, is_first=new_episode,
                is_last=is_last, is_terminal=is_terminal, episode_return=episode_return)
    metrics = dict(state.metrics, physics_resets=state.metrics['physics_resets']
                   + (~finite).astype(jnp.int32))
    return state.replace(pipeline_state=data, obs=self.render(data), reward=reward,
                         done=is_last.astype(jnp.float32), metrics=metrics, info=info)
