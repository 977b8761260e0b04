"""The JAX ray caster against MuJoCo's own OpenGL renderer (Mesa EGL on a CPU machine)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import render as render_lib

mujoco = pytest.importorskip('mujoco')
dm_suite = pytest.importorskip('dm_control.suite')


def reference_pairs(num_states=20, seed=0, options=render_lib.RenderOptions()):
  """(ours, MuJoCo's, our mask, MuJoCo's mask) for random walker states of dm_control's model."""
  dm = dm_suite.load('walker', 'walk', task_kwargs={'random': seed})
  physics = dm.physics
  model = physics.model.ptr
  scene = render_lib.make_scene(model, options)
  ours_fn = jax.jit(lambda *a: render_lib.render(scene, options, *a))
  mask_fn = jax.jit(lambda *a: render_lib.silhouette(scene, options, *a))
  try:
    renderer = mujoco.Renderer(model, options.image_size, options.image_size)
  except Exception as e:  # pragma: no cover - a machine without EGL
    pytest.skip(f'MuJoCo renderer unavailable: {e}')
  rng = np.random.default_rng(seed)
  out = []
  for _ in range(num_states):
    dm.reset()
    for _ in range(rng.integers(0, 40)):     # random poses, on the floor and in the air
      dm.step(rng.uniform(-1, 1, 6))
    data = physics.data.ptr
    renderer.update_scene(data, camera=0)
    ref = renderer.render().copy()
    renderer.enable_segmentation_rendering()
    renderer.update_scene(data, camera=0)
    seg = renderer.render().copy()
    renderer.disable_segmentation_rendering()
    ref_mask = (seg[..., 0] >= 1) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    args = (data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3), data.subtree_com)
    out.append((np.asarray(ours_fn(*args)), ref, np.asarray(mask_fn(*args)), ref_mask))
  renderer.close()
  return out


def test_render_matches_mujoco():
  pairs = reference_pairs()
  mae = [np.abs(o.astype(np.float64) - r).mean() for o, r, _, _ in pairs]
  iou = [(m & rm).sum() / max(1, (m | rm).sum()) for _, _, m, rm in pairs]
  print(f'render vs MuJoCo over {len(pairs)} states: MAE/255 mean {np.mean(mae):.2f} '
        f'max {np.max(mae):.2f}; silhouette IoU min {np.min(iou):.3f} mean {np.mean(iou):.3f}')
  assert np.mean(mae) <= 8.0
  assert np.min(iou) >= 0.9


def test_render_jits_vmaps_and_scans():
  env = envs.make('walker_walk', image_size=16)
  states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 8))
  data = states.pipeline_state

  def scan_render(d):
    def body(c, _):
      return c, env.render(d)
    return jax.lax.scan(body, 0, None, length=2)[1]

  frames = jax.jit(jax.vmap(scan_render))(data)
  assert frames.shape == (8, 2, 16, 16, 3) and frames.dtype == jnp.uint8
  # Same frame as the env's own observation: two compilations round differently, which moves
  # a colour by 1 or flips a grazing ray at a silhouette, in a handful of pixels at most.
  diff = np.abs(np.asarray(frames[:, 0], np.int32) - np.asarray(states.obs, np.int32)).max(-1)
  assert np.mean(diff > 1) < 0.01
  assert len(np.unique(np.asarray(frames).reshape(-1, 3), axis=0)) > 10   # not a flat image


def test_render_options_change_the_image():
  env_full = envs.make('walker_walk', image_size=32)
  env_flat = envs.make('walker_walk', image_size=32, shadows=False, reflection=False)
  data = jax.jit(env_full.reset_data)(jax.random.PRNGKey(3))
  full, flat = np.asarray(env_full.render(data)), np.asarray(env_flat.render(data))
  assert np.any(full != flat)
  ss = envs.make('walker_walk', image_size=32, supersample=2).render(data)
  assert ss.shape == (32, 32, 3)


@pytest.mark.parametrize('shadows,reflection', [(True, True), (False, False)])
def test_pallas_kernel_draws_what_the_xla_render_draws(shadows, reflection):
  # Interpret mode on the CPU runs the kernel's own code (the Triton form: tuples of [T]
  # arrays, the unrolled capsule loops, host-side rays and sky), tile by tile.
  kw = dict(image_size=32, shadows=shadows, reflection=reflection)
  xla, pallas = envs.make('walker_walk', **kw), envs.make('walker_walk', render_backend='pallas', **kw)
  # Reset poses: random joint angles (DMC's walker reset), the walker off the floor.
  data = jax.jit(jax.vmap(xla.reset_data))(jax.random.split(jax.random.PRNGKey(5), 3))
  ref = np.asarray(jax.jit(jax.vmap(xla.render))(data), np.int32)
  out = np.asarray(jax.jit(jax.vmap(pallas.render))(data), np.int32)
  assert out.shape == ref.shape == (3, 32, 32, 3)
  diff = np.abs(out - ref)
  # The same formulas in the same order; only rounding (fused multiply-adds) may differ.
  assert diff.max() <= 1 and np.mean(diff > 0) < 0.005
  assert len(np.unique(out.reshape(-1, 3), axis=0)) > 10


def test_pallas_backend_rejects_what_it_cannot_draw():
  with pytest.raises(ValueError, match='supersample'):
    envs.make('walker_walk', image_size=16, supersample=2, render_backend='pallas')
  with pytest.raises(ValueError, match="render_backend must be one of"):
    envs.make('walker_walk', render_backend='opengl')
  from envs import render_pallas
  env = envs.make('walker_walk', image_size=16)
  data = jax.jit(env.reset_data)(jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match='Scene.capsule_ids is traced'):
    jax.jit(lambda scene: render_pallas.render(scene, env.render_options, data.geom_xpos,
                                                data.geom_xmat, data.subtree_com))(env.scene)
  with pytest.raises(ValueError, match='tile must be a power of two'):
    render_pallas.render(env.scene, env.render_options, data.geom_xpos, data.geom_xmat,
                         data.subtree_com, tile=100)


def test_config_knows_the_render_backends_the_env_has():
  from envs.walker import RENDER_BACKENDS
  from mjx_kandreamer import config
  assert config.schema()['impl.render_backend'].choices == RENDER_BACKENDS
  from mjx_kandreamer import trainer
  cfg = config.load('smoke', ['impl.render_backend="pallas"'])
  assert trainer.make_env(cfg).render_backend == 'pallas'          # the key reaches the env
  assert trainer.make_env(config.load('smoke')).render_backend == 'auto'
  with pytest.raises(config.ConfigError, match='impl.render_backend'):
    config.load('smoke', ['impl.render_backend="opengl"'])


def test_auto_backend_draws_the_array_code_frames_off_the_gpu():
  # 'auto' is the kernel on a GPU and envs/render.py elsewhere: here the same frames as 'xla'.
  import envs
  auto = envs.make('walker_walk', render_backend='auto')
  xla = envs.make('walker_walk', render_backend='xla')
  state = jax.jit(auto.reset)(jax.random.PRNGKey(0))
  np.testing.assert_array_equal(np.asarray(jax.jit(auto.render)(state.pipeline_state)),
                                np.asarray(jax.jit(xla.render)(state.pipeline_state)))
  assert envs.make('walker_walk', supersample=2).render_backend == 'xla'   # the kernel draws 1 ray
