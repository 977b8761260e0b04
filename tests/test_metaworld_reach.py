"""metaworld_reach against the real MetaWorld reach-v3 (metaworld 3.1.1, mujoco 3.3.0).

The reference is tests/fixtures/reach_v3_fixture.npz, recorded from MetaWorld in its own
environment by tests/fixtures/record_metaworld_reach.py: 384 transitions (random and scripted
actions) with their rewards and next states, and MuJoCo's 64x64 `corner2` frames and geom
segmentation of 48 of the states.
"""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import metaworld_reach as mw
from envs import render_primitives as rp

FIXTURE = os.path.join(os.path.dirname(__file__), 'fixtures', 'reach_v3_fixture.npz')
pytestmark = pytest.mark.xdist_group('metaworld_reach')


@pytest.fixture(scope='module')
def ref():
  return dict(np.load(FIXTURE))


@pytest.fixture(scope='module')
def env():
  return envs.make('metaworld_reach')


def _data(env, qpos, mocap_pos, goal, qvel=None, ctrl=None, warm=None):
  """MJX data of one recorded state, the goal on its mocap body, kinematics done."""
  d = mjx.make_data(env.model)
  f = lambda x: jnp.asarray(x, jnp.float32)
  d = d.replace(qpos=f(qpos), mocap_pos=jnp.stack([f(mocap_pos), f(goal)]),
                mocap_quat=jnp.tile(f(mw.MOCAP_QUAT), (2, 1)))
  if qvel is not None:
    d = d.replace(qvel=f(qvel), ctrl=f(ctrl), qacc_warmstart=f(warm))
  return mjx.kinematics(env.model, d)


def test_reward_matches_metaworld_on_every_recorded_transition(ref):
  reward, success = jax.vmap(mw.reach_reward)(jnp.asarray(ref['next_tcp'], jnp.float32),
                                              jnp.asarray(ref['goal'], jnp.float32))
  assert ref['success'].sum() >= 20 and len(reward) >= 200
  np.testing.assert_allclose(np.asarray(reward), ref['reward'], atol=1e-4)
  np.testing.assert_array_equal(np.asarray(success), ref['success'] > 0)


def test_tcp_is_the_fingertip_midpoint(env, ref):
  d = jax.jit(jax.vmap(lambda q, m, g: _data(env, q, m, g)))(
      ref['qpos'][:64], ref['mocap_pos'][:64], ref['goal'][:64])
  tcp = jax.vmap(env.tcp)(d)
  assert np.abs(np.asarray(tcp) - ref['tcp'][:64]).max() < 1e-4
  np.testing.assert_allclose(np.asarray(jax.vmap(env.goal)(d)), ref['goal'][:64], atol=1e-6)


# States per vmapped call. On a CPU, a batch of MJX steps above ~300 worlds can deadlock
# jaxlib's batched LAPACK Cholesky (MJX's Newton solver): its ParallelBatchMap waits for tasks
# on the intra-op pool whose threads XLA's own parallel loop already holds (seen on 2 cores:
# 0% CPU, every thread in a futex wait; 384 states hung in 4 of 4 tries, 320 in 1 of 2, 288
# and fewer never in 7). The GPU's solver is cuSOLVER's.
CHUNK = 192


def test_one_control_step_moves_the_hand_as_metaworld(env, ref):
  """From all 384 recorded states and actions, one control step (5 physics steps) of our MJX
  model: the hand lands within 1 mm of MetaWorld's (median), the mocap target exactly."""
  ref = {k: v for k, v in ref.items() if np.ndim(v) and len(v) == 384}
  def step(q, v, ctrl, warm, mocap, goal, action):
    d = _data(env, q, mocap, goal, v, ctrl, warm)
    d, reward = env.control_step(d, action)
    return d.xpos[env.mj_model.body('hand').id], d.mocap_pos[0], reward
  run = jax.jit(jax.vmap(step))
  keys = ('qpos', 'qvel', 'ctrl', 'qacc_warmstart', 'mocap_pos', 'goal', 'action')
  parts = [run(*(ref[k][i:i + CHUNK] for k in keys)) for i in range(0, 384, CHUNK)]
  hand, target, reward = (np.concatenate(p) for p in zip(*parts))
  err = np.linalg.norm(np.asarray(hand) - ref['next_hand_xpos'], axis=1)
  moved = np.linalg.norm(ref['next_hand_xpos'] - ref['hand_xpos'], axis=1)
  assert np.median(err) < 1e-3, (np.median(err), np.median(moved))
  assert np.percentile(err, 95) < 3e-3
  np.testing.assert_allclose(np.asarray(target), ref['next_mocap_pos'], atol=1e-6)
  np.testing.assert_allclose(np.asarray(reward), ref['reward'], atol=0.05, rtol=0.02)


def test_reset_is_metaworlds_hand_reset(env, ref):
  """The robot's state after reset, against MetaWorld's (the same every episode there)."""
  s = jax.jit(env.reset)(jax.random.key(0))
  d = s.pipeline_state
  hand = np.asarray(d.xpos[env.mj_model.body('hand').id])
  expect = _data(env, ref['reset_qpos'][0], ref['reset_mocap_pos'][0], ref['reset_goal'][0])
  assert np.linalg.norm(hand - np.asarray(expect.xpos[env.mj_model.body('hand').id])) < 2e-3
  assert float(jnp.abs(d.qvel[9:]).max()) == 0.0            # the object rests
  np.testing.assert_allclose(np.asarray(d.mocap_pos[0]), mw.HAND_INIT, atol=1e-6)


def test_reset_draws_object_and_goal_from_metaworlds_ranges(env):
  keys = jax.random.split(jax.random.key(1), 256)
  obj, goal = jax.jit(jax.vmap(env.sample_obj_goal))(keys)
  obj, goal = np.asarray(obj), np.asarray(goal)
  assert (obj >= mw.OBJ_LOW - 1e-6).all() and (obj <= mw.OBJ_HIGH + 1e-6).all()
  assert (goal >= mw.GOAL_LOW - 1e-6).all() and (goal <= mw.GOAL_HIGH + 1e-6).all()
  assert (np.linalg.norm(obj[:, :2] - goal[:, :2], axis=1) >= mw.MIN_OBJ_GOAL_XY).all()
  assert len(np.unique(goal[:, 0])) == 256           # a fresh goal per key


def frames_and_geoms(env, ref):
  """Our frames [48, 64, 64, 3] of the fixture's rendered states and the geom id drawn at each
  pixel (-1: floor or sky, -2: a site)."""
  idx = ref['frame_index']
  def frame(q, m, g):
    d = _data(env, q, m, g)
    return rp.render_mask(env.scene, 64, d.geom_xpos, d.geom_xmat, d.site_xpos, d.site_xmat)
  img, prim = jax.jit(jax.vmap(frame))(ref['qpos'][idx], ref['mocap_pos'][idx], ref['goal'][idx])
  geom_of = np.where(np.asarray(env.scene.source) == 0, np.asarray(env.scene.index), -2)
  prim = np.asarray(prim)
  return np.asarray(img), np.where(prim >= 0, geom_of[np.maximum(prim, 0)], -1)


def arm_geoms(model) -> np.ndarray:
  """[ngeom] whether a geom belongs to the arm (the subtree of right_arm_base_link)."""
  root = model.body('right_arm_base_link').id
  def in_arm(b):
    while b > 0 and b != root:
      b = model.body_parentid[b]
    return b == root
  return np.array([in_arm(model.geom_bodyid[g]) for g in range(model.ngeom)])


def test_frames_match_mujocos_render_of_metaworld(env, ref):
  """Mean absolute error <= 12/255 per frame and the arm's silhouette IoU >= 0.8 (median; no
  frame under 0.75) against MuJoCo's render of the same 48 states; the sites (the goal and the
  fingertips: 0-3 pixels a frame at 64x64, the whole of what the agent sees of its goal) on
  the pixels where MuJoCo draws them, all but at most 2 of the 48 frames' site pixels."""
  img, geoms = frames_and_geoms(env, ref)
  sites, their_sites = geoms == -2, ref['seg_geom'] == -2
  assert their_sites.sum() >= 48 and (sites ^ their_sites).sum() <= 2, (
      their_sites.sum(), (sites ^ their_sites).sum())
  arm = arm_geoms(env.mj_model)
  ours = (geoms >= 0) & arm[np.maximum(geoms, 0)]
  seg = ref['seg_geom']
  theirs = (seg >= 0) & arm[np.maximum(seg, 0)]
  iou = (ours & theirs).sum((1, 2)) / (ours | theirs).sum((1, 2))
  mae = np.abs(img.astype(np.float64) - ref['frames']).mean((1, 2, 3))
  assert mae.max() <= 12.0, mae.max()
  assert np.median(iou) >= 0.8 and iou.min() >= 0.75, (np.median(iou), iou.min())


def test_each_primitive_kind_is_solved_on_its_own_run_of_the_sorted_scene(env):
  # make_scene orders the primitives by kind, so that each kind's ray solver runs on its own
  # primitives only; a Scene out of that order is refused, not drawn wrong.
  kinds = env.scene.kind
  assert list(kinds) == sorted(kinds) and {rp.BOX, rp.SPHERE, rp.ELLIPSOID} <= set(kinds)
  shuffled = dataclasses.replace(env.scene, kind=tuple(reversed(kinds)))
  with pytest.raises(ValueError, match='sorted by kind'):
    rp.intersect(shuffled, jnp.zeros((len(kinds), 3)), jnp.tile(jnp.eye(3), (len(kinds), 1, 1)),
                 jnp.zeros(3), jnp.array([0.0, 0.0, -1.0]))


def test_episode_contract_and_auto_reset(env):
  """250 agent steps per episode (500 control steps at action repeat 2), uint8 frames,
  rewards in [0, 20] per agent step, and a fresh episode after the last step."""
  assert env.agent_steps_per_episode == 250 and env.action_size == 4
  s = jax.jit(env.reset)(jax.random.key(2))
  assert s.obs.shape == (64, 64, 3) and s.obs.dtype == jnp.uint8 and bool(s.info['is_first'])
  step = jax.jit(env.step)
  s = s.replace(info=dict(s.info, control_step=jnp.asarray(498, jnp.int32)))
  s = step(s, jnp.array([0.3, -0.2, 0.1, 1.0]))
  assert bool(s.info['is_last']) and not bool(s.info['is_terminal'])
  assert 0.0 <= float(s.reward) <= 20.0
  s2 = step(s, jnp.zeros(4))
  assert bool(s2.info['is_first']) and float(s2.reward) == 0.0
  assert not np.allclose(np.asarray(env.goal(s2.pipeline_state)), np.asarray(env.goal(s.pipeline_state)))


def test_bad_options_name_the_culprit():
  with pytest.raises(ValueError, match='camera'):
    envs.make('metaworld_reach', camera='side')
  with pytest.raises(ValueError, match='reflection'):
    envs.make('metaworld_reach', reflection=True)
  with pytest.raises(ValueError, match='mesh_fit'):
    envs.make('metaworld_reach', mesh_fit='hull')
  with pytest.raises(ValueError, match='matmul_precision'):
    envs.make('metaworld_reach', matmul_precision='fp8')
  with pytest.raises(TypeError, match='supersample'):
    envs.make('metaworld_reach', supersample=2)
