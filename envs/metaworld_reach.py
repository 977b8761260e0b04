"""MetaWorld's `reach-v3` (Sawyer arm, reach a random goal) in MuJoCo MJX, observed as pixels.

A `PixelEnv` (envs/base.py): this file is the task. The scene is the installed `metaworld`
package's own `sawyer_xyz/sawyer_reach_v3.xml` (read from the package, never copied; install it
with `pip install --no-deps metaworld==3.1.1`: its `mujoco==3.3.0` pin conflicts with this
project's MuJoCo, and only its asset files are read).

- Control, as `SawyerXYZEnv.step`: the mocap target moves by 0.01 * clip(a[:3], -1, 1) and is
  clipped to the hand's box (-0.5, 0.40, 0.05)..(0.5, 1.0, 0.5), its orientation held at the
  quaternion (1, 0, 1, 0) / sqrt 2; the gripper's two position actuators get (a[3], -a[3]).
  Five physics steps of 2.5 ms per control step; the hand follows the mocap through the weld
  that MetaWorld rewrites at start-up (zero offset, torquescale 5).
- Reward, `reach-v3`'s (v2) formula per control step at the post-step state, summed over
  `action_repeat`: d = |tcp - goal| with tcp the midpoint of the two fingertip sites,
  m = |(0, 0.6, 0.2) - goal|; r = 10 where d <= 0.05, else 10 / (9 ((d - 0.05) / m)^2 + 1)
  (the long-tail tolerance at value 0.1 on the margin). Success is d <= 0.05.
- Reset, as `reset_model`: the robot's state after MetaWorld's hand reset (250 physics steps
  towards (0, 0.6, 0.2) with the gripper open) is the same every episode, so it is computed
  once here; the object is drawn uniformly from [-0.1, 0.1] x [0.6, 0.7] (on the table) and the
  goal from [-0.1, 0.1] x [0.8, 0.9] x [0.05, 0.3], redrawn while their xy distance is under
  0.15, from the JAX key. 500 control steps per episode, no terminal states.
- Goal: a site on a second mocap body, so that each world carries its own goal in its data
  and the ray caster draws it (MetaWorld moves the model's world site instead).
- Contacts, only where reaching meets them: the two finger pads against the table top. MJX
  lacks cylinder-box collisions, so the object (a cylinder the reward never reads) is held in
  place without contacts; the arm's meshes collide in MetaWorld only with the table and walls.
  `tests/test_metaworld_reach.py` measures the hand's motion against MetaWorld's.
- Pixels: envs/render_primitives.py's ray caster from the `corner2` camera (the paper's view;
  MetaWorld's frames there look upside down because that camera is rolled), mesh links drawn
  as a primitive fitted to their vertices (`mesh_fit`: ellipsoids by default, the closest to
  MuJoCo's frames of the three; BENCHMARKS.md gives the figures), the table's leg frame not.

On the CPU, XLA's fusion emitters take ~0.3 s per MJX kinematics call for the Sawyer's 34-body
tree; `XLA_FLAGS=--xla_cpu_use_fusion_emitters=false` brings it under 1 ms. Importing `envs`
sets that flag (envs.CPU_FLAG) unless XLA_FLAGS names it or the installed jaxlib lacks it (0.11
dropped it, and XLA aborts on an unknown flag); the env warns on a CPU where the flag is not in
effect.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import warnings
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import render_primitives
from envs.base import PixelEnv, check_options, with_precision

XML = os.path.join('assets', 'sawyer_xyz', 'sawyer_reach_v3.xml')
INSTALL = "pip install --no-deps metaworld==3.1.1"

# MetaWorld's reach-v3 constants (metaworld/envs/sawyer_reach_v3.py, sawyer_xyz_env.py).
HAND_LOW = np.array([-0.5, 0.40, 0.05])
HAND_HIGH = np.array([0.5, 1.0, 0.5])
HAND_INIT = np.array([0.0, 0.6, 0.2])
OBJ_LOW, OBJ_HIGH = np.array([-0.1, 0.6, 0.02]), np.array([0.1, 0.7, 0.02])
GOAL_LOW, GOAL_HIGH = np.array([-0.1, 0.8, 0.05]), np.array([0.1, 0.9, 0.3])
MIN_OBJ_GOAL_XY = 0.15
ACTION_SCALE = 0.01
MOCAP_QUAT = np.array([1.0, 0.0, 1.0, 0.0]) / np.sqrt(2.0)
WELD = np.array([0, 0, 0, 0, 0, 0, -1, 0, 0, 0, 5.0])   # MetaWorld's reset_mocap_welds row
TARGET_RADIUS = 0.05
FRAME_SKIP = 5
EPISODE_STEPS = 500
HAND_RESET_STEPS = 250
CONTACT_GEOMS = ('rightpad_geom', 'leftpad_geom')        # collide with the table top only
TABLE_TOP = 3                                            # the table's collision box
CAMERAS = ('corner2', 'corner', 'corner3', 'corner4', 'topview')
MESH_FITS = render_primitives.MESH_FITS


def asset_dir() -> str:
  """The installed `metaworld` package's folder (found without importing it)."""
  spec = importlib.util.find_spec('metaworld')
  if spec is None or not spec.submodule_search_locations:
    raise FileNotFoundError(f'metaworld_reach needs the metaworld package\'s assets: {INSTALL}')
  folder = list(spec.submodule_search_locations)[0]
  if not os.path.isfile(os.path.join(folder, XML)):
    raise FileNotFoundError(f'{os.path.join(folder, XML)} is missing; reinstall: {INSTALL}')
  return folder


def _warn_if_slow_on_cpu():
  import envs
  if envs.CPU_FLAG_SET or jax.default_backend() != 'cpu':
    return
  why = (f'jaxlib {envs.JAXLIB_VERSION} has no such flag' if not envs.CPU_FLAG_KNOWN else
         'the flags name it otherwise, or a JAX backend started before `import envs` set it')
  warnings.warn(f'metaworld_reach on the CPU without XLA_FLAGS={envs.CPU_FLAG} in effect ({why}):'
                ' its physics runs ~300x slower (measured with jaxlib 0.10)', stacklevel=3)


def reach_reward(tcp, goal):
  """(reward, success) of reach-v3 (module docstring)."""
  d = jnp.linalg.norm(tcp - goal)
  margin = jnp.linalg.norm(jnp.asarray(HAND_INIT, jnp.float32) - goal)
  x = (d - TARGET_RADIUS) / margin
  reward = jnp.where(d <= TARGET_RADIUS, 10.0, 10.0 / (9.0 * x * x + 1.0))
  return reward, d <= TARGET_RADIUS


def build_model(solver_iterations: Optional[int] = None,
                ls_iterations: Optional[int] = None) -> mujoco.MjModel:
  """The reach-v3 scene with MetaWorld's weld, a goal mocap body and this file's contacts;
  the solver's iterations are the XML's (MetaWorld's 50 and 50) where None."""
  spec = mujoco.MjSpec.from_file(os.path.join(asset_dir(), XML))
  goal_site = spec.site('goal')
  size, rgba = list(goal_site.size), list(goal_site.rgba)
  spec.delete(goal_site)
  body = spec.worldbody.add_body(name='goal', mocap=True, pos=[-0.1, 0.8, 0.2])
  body.add_site(name='goal', size=size, rgba=rgba)
  m = spec.compile()
  m.eq_data[0, :len(WELD)] = WELD
  m.geom_contype[:] = 0
  m.geom_conaffinity[:] = 0
  for name in CONTACT_GEOMS:
    m.geom_contype[m.geom(name).id] = 1
  m.geom_conaffinity[TABLE_TOP] = 1
  m.body_gravcomp[m.body('obj').id] = 1.0                 # held in place, no contacts
  if solver_iterations is not None:
    m.opt.iterations = int(solver_iterations)
  if ls_iterations is not None:
    m.opt.ls_iterations = int(ls_iterations)
  return m


def hand_reset_state(m: mujoco.MjModel) -> mujoco.MjData:
  """MetaWorld's `_reset_hand` from `mj_resetData`: the mocap held at HAND_INIT, the gripper
  commanded open, HAND_RESET_STEPS physics steps."""
  d = mujoco.MjData(m)
  d.ctrl[:] = [-1.0, 1.0]
  for _ in range(HAND_RESET_STEPS):
    d.mocap_pos[0], d.mocap_quat[0] = HAND_INIT, MOCAP_QUAT
    mujoco.mj_step(m, d)
  mujoco.mj_forward(m, d)
  return d


class MetaWorldReach(PixelEnv):
  """One reach-v3 world. Observation: uint8 image [size, size, 3]."""

  has_success = True

  def __init__(self, action_repeat: int = 2, image_size: int = 64, camera: str = 'corner2',
               shadows: bool = True, reflection: bool = False, mesh_fit: str = 'ellipsoid',
               solver_iterations: Optional[int] = 10, ls_iterations: Optional[int] = 4,
               matmul_precision: Optional[str] = 'highest', render_backend: str = 'auto'):
    check_options(matmul_precision, action_repeat=action_repeat, image_size=image_size)
    _warn_if_slow_on_cpu()
    if camera not in CAMERAS:
      raise ValueError(f'metaworld_reach camera must be one of {CAMERAS}, got {camera!r}')
    if reflection:
      raise ValueError('metaworld_reach draws no reflections (they change no pixel of '
                       'MetaWorld\'s frames): reflection must be False')
    if render_backend not in ('auto', 'xla'):
      raise ValueError(f'metaworld_reach renders with XLA only; render_backend {render_backend!r}')
    if mesh_fit not in MESH_FITS:
      raise ValueError(f'mesh_fit must be one of {MESH_FITS}, got {mesh_fit!r}')
    self.action_repeat = int(action_repeat)
    self.episode_control_steps = EPISODE_STEPS
    self.image_size = int(image_size)
    self.matmul_precision = matmul_precision
    # The reset state is computed at MetaWorld's solver settings, the MJX model at ours.
    reset = hand_reset_state(build_model())
    self.mj_model = build_model(solver_iterations, ls_iterations)
    self.model = mjx.put_model(self.mj_model, impl='jax')
    self.scene = render_primitives.make_scene(self.mj_model, camera, mesh_fit)
    if not shadows:
      self.scene = dataclasses.replace(self.scene, shadow_light=jnp.zeros((0,), jnp.int32))
    m = self.mj_model
    self._tips = jnp.array([m.site('rightEndEffector').id, m.site('leftEndEffector').id])
    self._obj_qpos = int(m.jnt_qposadr[m.joint('objjoint').id])
    self._goal_mocap = int(m.body_mocapid[m.body('goal').id])
    obj_dof = int(m.jnt_dofadr[m.joint('objjoint').id])
    qvel = reset.qvel.copy()
    qvel[obj_dof:obj_dof + 6] = 0.0
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    # Every episode starts from this state; reset_data places the object and the goal in it.
    self._reset = mjx.make_data(self.model).replace(
        qpos=f32(reset.qpos), qvel=f32(qvel), ctrl=f32(reset.ctrl), mocap_pos=f32(reset.mocap_pos),
        mocap_quat=f32(reset.mocap_quat), qacc_warmstart=f32(reset.qacc_warmstart))

  @property
  def observation_size(self):
    return (self.image_size, self.image_size, 3)

  @property
  def action_size(self) -> int:
    return 4

  @with_precision
  def reset_data(self, key: jax.Array) -> mjx.Data:
    obj, goal = self.sample_obj_goal(key)
    r = self._reset
    qpos = r.qpos.at[self._obj_qpos:self._obj_qpos + 7].set(
        jnp.concatenate([obj, jnp.array([1.0, 0.0, 0.0, 0.0])]))
    data = r.replace(qpos=qpos, mocap_pos=r.mocap_pos.at[self._goal_mocap].set(goal))
    return mjx.kinematics(self.model, data)

  def sample_obj_goal(self, key):
    """Rejection sampling as reset_model does it: redraw while the xy distance is < 0.15."""
    low = jnp.asarray(np.concatenate([OBJ_LOW, GOAL_LOW]), jnp.float32)
    high = jnp.asarray(np.concatenate([OBJ_HIGH, GOAL_HIGH]), jnp.float32)
    draw = lambda k: jax.random.uniform(k, (6,), minval=low, maxval=high)
    too_close = lambda v: jnp.linalg.norm(v[:2] - v[3:5]) < MIN_OBJ_GOAL_XY

    def body(carry):
      k, _ = carry
      k, sub = jax.random.split(k)
      return k, draw(sub)
    key, sub = jax.random.split(key)
    _, v = jax.lax.while_loop(lambda c: too_close(c[1]), body, (key, draw(sub)))
    return v[:3], v[3:]

  def goal(self, data) -> jax.Array:
    return data.mocap_pos[self._goal_mocap]

  def tcp(self, data) -> jax.Array:
    return data.site_xpos[self._tips].mean(0)

  def apply_action(self, data, action):
    """The mocap target and gripper controls of one control step (module docstring)."""
    a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    target = data.mocap_pos[0] + ACTION_SCALE * a[:3]
    target = jnp.clip(target, HAND_LOW.astype(np.float32), HAND_HIGH.astype(np.float32))
    return data.replace(mocap_pos=data.mocap_pos.at[0].set(target),
                        mocap_quat=data.mocap_quat.at[0].set(jnp.asarray(MOCAP_QUAT, jnp.float32)),
                        ctrl=jnp.stack([a[3], -a[3]]))

  @with_precision
  def control_step(self, data, action):
    """One control step: (data with post-step kinematics, reward)."""
    data = self.apply_action(data, action)
    data = jax.lax.fori_loop(0, FRAME_SKIP, lambda _, d: mjx.step(self.model, d), data)
    data = mjx.kinematics(self.model, data)
    return data, reach_reward(self.tcp(data), self.goal(data))[0]

  def success(self, data) -> jax.Array:
    """MetaWorld's per-step `info['success']`: the hand within 0.05 m of the goal."""
    return reach_reward(self.tcp(data), self.goal(data))[1]

  @with_precision
  def render(self, data) -> jax.Array:
    return render_primitives.render(self.scene, self.image_size, data.geom_xpos,
                                    data.geom_xmat, data.site_xpos, data.site_xmat)
