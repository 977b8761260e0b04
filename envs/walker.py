"""DMC's planar walker (stand, walk, run) in MuJoCo MJX, observed as 64x64 RGB pixels.

A `PixelEnv` (envs/base.py: reset, step and the episode protocol): this file is the task, its
physics, reward, reset distribution and pixels.

- Physics: `envs/assets/walker.xml`, the suite's model and numbers (timestep 0.0025 s, 10
  physics steps per control step, 1000 control steps per episode). MJX `impl="jax"`, Newton
  solver, at most 10 solver and 4 line-search iterations by default (MuJoCo's are 100 and 50):
  under vmap every iteration runs for every world and the solver's loop waits for the slowest
  one, and (10, 4) keeps dm_control's trajectories to the parity that (100, 50) has
  (benchmarks/solver_parity.py; figures in BENCHMARKS.md).
  `solver_iterations=100, ls_iterations=50` restores MuJoCo's defaults.
- Precision: physics, reward and pixels trace under `matmul_precision='highest'` (true float32
  products). JAX's default on Ampere and later GPUs is TF32 for float32 matmuls, which MuJoCo
  Playground found to break training (mujoco_playground issue 86); the CPU parity above holds
  for float32 only. None leaves JAX's default.
- Reward: dm_control's `walker` task formula (tolerance with gaussian and linear sigmoids),
  computed per control step at the post-step state and summed over `action_repeat`.
- Episodes: reset as dm_control's `randomize_limited_and_rotational_joints` (limited hinges
  uniform in range, the torso pitch uniform in [-pi, pi], root slides at 0, zero velocity);
  1000 control steps, no terminal states (the time limit gives `is_last` alone).
"""

from __future__ import annotations

import os
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import render as render_lib
from envs import render_pallas
from envs.base import PixelEnv, check_options, with_precision

XML_PATH = os.path.join(os.path.dirname(__file__), 'assets', 'walker.xml')

# dm_control/suite/walker.py
_STAND_HEIGHT = 1.2
_WALK_SPEED = 1.0
_RUN_SPEED = 8.0
TASK_SPEEDS = {'stand': 0.0, 'walk': _WALK_SPEED, 'run': _RUN_SPEED}

# How frames are drawn: 'xla', envs/render.py's array code; 'pallas', the same ray caster as one
# Pallas kernel per pixel tile (envs/render_pallas.py; Triton on GPUs, interpret mode elsewhere);
# 'auto', the kernel where the program runs on a GPU and the array code elsewhere (the same
# frames; BENCHMARKS.md compares them).
RENDER_BACKENDS = ('auto', 'xla', 'pallas')

CONTROL_TIMESTEP = 0.025          # seconds per control step (dm_control's walker)
TIME_LIMIT = 25.0                 # seconds per episode


def tolerance(x, lower, upper, margin, sigmoid='gaussian', value_at_margin=0.1):
  """dm_control.utils.rewards.tolerance for margin > 0 and the two sigmoids the walker uses."""
  in_bounds = (lower <= x) & (x <= upper)
  d = jnp.where(x < lower, lower - x, x - upper) / margin
  if sigmoid == 'gaussian':
    scale = np.sqrt(-2.0 * np.log(value_at_margin))
    value = jnp.exp(-0.5 * (d * scale) ** 2)
  elif sigmoid == 'linear':
    scaled = d * (1.0 - value_at_margin)
    value = jnp.where(jnp.abs(scaled) < 1.0, 1.0 - scaled, 0.0)
  else:
    raise ValueError(f'unknown sigmoid {sigmoid!r}; known: gaussian, linear')
  return jnp.where(in_bounds, 1.0, value)


def walker_reward(torso_height, torso_upright, horizontal_velocity, move_speed):
  """dm_control's PlanarWalker.get_reward from the three physical quantities it reads."""
  standing = tolerance(torso_height, _STAND_HEIGHT, jnp.inf, _STAND_HEIGHT / 2)
  upright = (1.0 + torso_upright) / 2.0
  stand_reward = (3.0 * standing + upright) / 4.0
  if move_speed == 0.0:
    return stand_reward
  move_reward = tolerance(horizontal_velocity, move_speed, jnp.inf, move_speed / 2,
                          sigmoid='linear', value_at_margin=0.5)
  return stand_reward * (5.0 * move_reward + 1.0) / 6.0


class Walker(PixelEnv):
  """One walker world. Observation: uint8 image [size, size, 3]."""

  def __init__(self, task: str = 'walk', action_repeat: int = 2, image_size: int = 64,
               camera: str = 'side', shadows: bool = True, reflection: bool = True,
               supersample: int = 1, solver_iterations: Optional[int] = 10,
               ls_iterations: Optional[int] = 4, matmul_precision: Optional[str] = 'highest',
               render_backend: str = 'auto'):
    if task not in TASK_SPEEDS:
      raise ValueError(f'unknown walker task {task!r}; known: {sorted(TASK_SPEEDS)}')
    check_options(matmul_precision, action_repeat=action_repeat, image_size=image_size,
                  supersample=supersample)
    if render_backend not in RENDER_BACKENDS:
      raise ValueError(f'render_backend must be one of {RENDER_BACKENDS}, got {render_backend!r}')
    self.render_backend = render_backend
    self.matmul_precision = matmul_precision
    self.task = task
    self.action_repeat = int(action_repeat)
    self._move_speed = TASK_SPEEDS[task]
    self.mj_model = mujoco.MjModel.from_xml_path(XML_PATH)
    if solver_iterations is not None:
      self.mj_model.opt.iterations = int(solver_iterations)
    if ls_iterations is not None:
      self.mj_model.opt.ls_iterations = int(ls_iterations)
    self.n_substeps = int(round(CONTROL_TIMESTEP / self.mj_model.opt.timestep))
    self.episode_control_steps = int(round(TIME_LIMIT / CONTROL_TIMESTEP))
    self.model = mjx.put_model(self.mj_model, impl='jax')
    self.render_options = render_lib.RenderOptions(
        image_size=int(image_size), camera=camera, shadows=shadows, reflection=reflection,
        supersample=int(supersample))
    if render_backend == 'pallas':
      render_pallas.check_options(self.render_options)
    if render_backend == 'auto' and self.render_options.supersample != 1:
      self.render_backend = 'xla'          # the kernel draws one ray per pixel
    self.scene = render_lib.make_scene(self.mj_model, self.render_options)

    m = self.mj_model
    self._torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, 'torso')
    # dm_control's reward reads the torso subtree's linear velocity sensor; its x in sensordata.
    sensor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, 'torso_subtreelinvel')
    self._torso_linvel_x = int(m.sensor_adr[sensor])
    limited, lo, hi, unlimited_hinge = [], [], [], []
    for j in range(m.njnt):
      adr = m.jnt_qposadr[j]
      jtype = int(m.jnt_type[j])
      if m.jnt_limited[j] and jtype in (int(mujoco.mjtJoint.mjJNT_HINGE),
                                        int(mujoco.mjtJoint.mjJNT_SLIDE)):
        limited.append(adr)
        lo.append(m.jnt_range[j, 0])
        hi.append(m.jnt_range[j, 1])
      elif not m.jnt_limited[j] and jtype == int(mujoco.mjtJoint.mjJNT_HINGE):
        unlimited_hinge.append(adr)
    self._limited_adr = jnp.array(limited, dtype=jnp.int32)
    self._limited_lo = jnp.array(lo, dtype=jnp.float32)
    self._limited_hi = jnp.array(hi, dtype=jnp.float32)
    self._hinge_adr = jnp.array(unlimited_hinge, dtype=jnp.int32)

  # -- the task ------------------------------------------------------------------------------

  @property
  def observation_size(self):
    s = self.render_options.image_size
    return (s, s, 3)

  @property
  def action_size(self) -> int:
    return self.mj_model.nu

  # -- pieces ------------------------------------------------------------------------------

  @with_precision
  def control_step(self, data: mjx.Data, action: jax.Array):
    """One control step of physics: the new data and its reward."""
    data = data.replace(ctrl=jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0))
    data = jax.lax.fori_loop(0, self.n_substeps, lambda _, d: mjx.step(self.model, d), data)
    data = self._post_step(data)
    return data, self.reward(data)

  @with_precision
  def reset_data(self, key: jax.Array) -> mjx.Data:
    k_lim, k_hinge = jax.random.split(key)
    qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
    qpos = qpos.at[self._limited_adr].set(jax.random.uniform(
        k_lim, self._limited_lo.shape, minval=self._limited_lo, maxval=self._limited_hi))
    qpos = qpos.at[self._hinge_adr].set(jax.random.uniform(
        k_hinge, self._hinge_adr.shape, minval=-jnp.pi, maxval=jnp.pi))
    data = mjx.make_data(self.model).replace(qpos=qpos)
    return self._post_step(data)

  def _post_step(self, data: mjx.Data) -> mjx.Data:
    """Positions and the velocity sensors at the current (qpos, qvel).

    mjx.step leaves kinematics and sensors from before its integration; reward and pixels need
    them at the new state, as dm_control's (legacy) step provides.
    """
    data = mjx.kinematics(self.model, data)
    data = mjx.com_pos(self.model, data)
    data = mjx.com_vel(self.model, data)
    return mjx.sensor_vel(self.model, data)

  def reward(self, data: mjx.Data) -> jax.Array:
    torso = self._torso
    return walker_reward(data.xpos[torso, 2], data.xmat[torso, 2, 2],
                         data.sensordata[self._torso_linvel_x], self._move_speed)

  @with_precision
  def render(self, data: mjx.Data) -> jax.Array:
    args = (self.scene, self.render_options, data.geom_xpos, data.geom_xmat, data.subtree_com)
    if self.render_backend == 'auto':
      return jax.lax.platform_dependent(cuda=lambda: render_pallas.render(*args),
                                        default=lambda: render_lib.render(*args))
    draw = render_pallas.render if self.render_backend == 'pallas' else render_lib.render
    return draw(*args)
