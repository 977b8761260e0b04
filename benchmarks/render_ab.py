"""Frames/s of two versions of the ray caster in one process, and how far their images differ.

git show 91ef62d:envs/render.py > /tmp/render_old.py
python benchmarks/render_ab.py --old /tmp/render_old.py --envs 4096 [--save ab.npz]
python benchmarks/render_ab.py --old pallas --envs 4096     # envs/render_pallas.py's kernel as 'old'
MUJOCO_GL=egl python benchmarks/render_ab.py --against-mujoco ab.npz    # elsewhere, afterwards

Both render the same 64 walker poses (random joint angles and heights, MuJoCo's forward
kinematics), tiled to --envs, jitted and vmapped, warm; the two are timed in turns, median of
--repeats. --save writes the first 64 frames of each and the poses (geom_xpos, geom_xmat,
subtree_com). --against-mujoco reads such a file (from a GPU, say) on a machine with MuJoCo's
renderer: it renders the same poses with MuJoCo (camera 0) and with this checkout's ray caster
here, and prints for each set of frames the mean absolute error against MuJoCo (0-255) and the
share of pixels more than 8/255 away from this machine's frames.
"""

import argparse
import functools
import importlib.util
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from envs.walker import XML_PATH


def load_module(path, name='render_old'):
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  sys.modules[name] = module          # dataclasses look their module up while it executes
  spec.loader.exec_module(module)
  return module


def poses(model, count=64, seed=0, each=None):
  """[(geom_xpos, geom_xmat, subtree_com)] of `count` random walker poses; `each(data)` is
  called on every pose's MjData (after forward kinematics) when given."""
  import mujoco
  import numpy as np
  data = mujoco.MjData(model)
  rng = np.random.default_rng(seed)
  out = []
  for _ in range(count):
    mujoco.mj_resetData(model, data)
    data.qpos[:] = model.qpos0 + rng.uniform(-0.5, 0.5, model.nq)
    data.qpos[1] = rng.uniform(0.2, 1.2)           # rootz: on the floor to airborne
    mujoco.mj_forward(model, data)
    if each is not None:
      each(data)
    out.append((data.geom_xpos.copy(), data.geom_xmat.reshape(-1, 3, 3).copy(),
                data.subtree_com.copy()))
  return out


def against_mujoco(path: str) -> dict:
  """Saved frames (`--save`) against MuJoCo's renderer and this machine's ray caster, on the
  same poses (checked against the saved ones)."""
  import jax
  import mujoco
  import numpy as np
  from envs import render
  saved = np.load(path)
  model = mujoco.MjModel.from_xml_path(XML_PATH)
  size = saved['new'].shape[1]
  renderer, reference = mujoco.Renderer(model, size, size), []

  def draw(data):
    renderer.update_scene(data, camera=0)
    reference.append(renderer.render().copy())
  try:
    ps = poses(model, count=saved['new'].shape[0], each=draw)
  finally:
    renderer.close()
  pose_diff = float(np.abs(np.stack([q[0] for q in ps]) - saved['geom_xpos']).max())
  if pose_diff > 1e-5:
    raise ValueError(f'{path}: its poses are not those of poses() (max |geom_xpos diff| {pose_diff:.3g})')
  options = render.RenderOptions()
  scene = render.make_scene(model, options)
  here = np.asarray(jax.jit(jax.vmap(lambda *a: render.render(scene, options, *a)))(
      saved['geom_xpos'], saved['geom_xmat'], saved['subtree_com'])).astype(float)
  reference = np.stack(reference).astype(float)
  out = {}
  for name, frames in (('saved old', saved['old']), ('saved new', saved['new']), ('here', here)):
    frames = frames.astype(float)
    mae = np.abs(frames - reference).mean(axis=(1, 2, 3))
    out[name] = dict(mae_mean=round(float(mae.mean()), 3), mae_max=round(float(mae.max()), 3),
                     frac_pixels_over_8_vs_here=float((np.abs(frames - here).max(-1) > 8).mean()))
  return out


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--old', default=None,
                 help="path of the other render.py, or 'pallas' for this checkout's Pallas kernel")
  p.add_argument('--tile', type=int, default=None,
                 help='with --old pallas: pixels per program (default render_pallas.TILE)')
  p.add_argument('--num-warps', type=int, default=None,
                 help='with --old pallas: warps per program (default render_pallas.NUM_WARPS)')
  p.add_argument('--envs', type=int, default=4096)
  p.add_argument('--repeats', type=int, default=10)
  p.add_argument('--save', default=None, metavar='NPZ')
  p.add_argument('--against-mujoco', default=None, metavar='NPZ',
                 help="compare a --save file's frames with MuJoCo's renderer (no timing)")
  args = p.parse_args(argv)
  if args.against_mujoco:
    if not os.path.isfile(args.against_mujoco):
      p.error(f'--against-mujoco {args.against_mujoco}: no such file')
    print(json.dumps(dict(bench='render_ab_vs_mujoco', file=args.against_mujoco,
                          **against_mujoco(args.against_mujoco))))
    return
  if args.old is None:
    p.error('--old is required (or --against-mujoco NPZ)')
  if args.old != 'pallas' and (args.tile or args.num_warps):
    p.error('--tile and --num-warps apply to --old pallas only')
  if args.old != 'pallas' and not os.path.isfile(args.old):
    p.error(f'--old {args.old}: no such file')
  if args.envs < 64 or args.envs % 64:
    p.error(f'--envs {args.envs}: must be a positive multiple of 64 (the poses are tiled)')
  import jax
  import jax.numpy as jnp
  import mujoco
  import numpy as np
  from benchmarks.common import commit, compile_barrier, device_name, timing_lock
  from envs import render as new
  if args.old == 'pallas':
    import types
    from envs import render_pallas
    kernel = dict(tile=args.tile or render_pallas.TILE,
                  num_warps=args.num_warps or render_pallas.NUM_WARPS)
    old = types.SimpleNamespace(RenderOptions=new.RenderOptions, make_scene=new.make_scene,
                                render=functools.partial(render_pallas.render, **kernel))
  else:
    old = load_module(args.old)
  model = mujoco.MjModel.from_xml_path(XML_PATH)
  ps = poses(model)
  batch = [jnp.asarray(np.tile(np.stack([q[k] for q in ps]), (args.envs // 64,) + (1,) * ps[0][k].ndim))
           for k in range(3)]
  fns = {}
  for name, module in (('old', old), ('new', new)):
    options = module.RenderOptions()
    scene = module.make_scene(model, options)
    fn = jax.vmap(lambda *a, m=module, s=scene, o=options: m.render(s, o, *a))
    fns[name] = jax.jit(fn).lower(*batch).compile()
  compile_barrier()
  with timing_lock():
    images = {k: np.asarray(f(*batch)) for k, f in fns.items()}
    times = {k: [] for k in fns}
    for _ in range(args.repeats):
      for k, f in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(*batch))
        times[k].append(time.perf_counter() - t0)
  diff = np.abs(images['old'].astype(int) - images['new'].astype(int))
  if args.save:
    np.savez_compressed(args.save, old=images['old'][:64], new=images['new'][:64],
                        geom_xpos=np.asarray(batch[0][:64]), geom_xmat=np.asarray(batch[1][:64]),
                        subtree_com=np.asarray(batch[2][:64]))
  print(json.dumps(dict(bench='render_ab', device=device_name(), commit=commit(), envs=args.envs,
                        old=args.old, **(kernel if args.old == 'pallas' else {}),
                        **{f'{k}_fps': round(args.envs / statistics.median(v))
                                         for k, v in times.items()},
                        max_diff=int(diff.max()), frac_pixels_over_8=float((diff.max(-1) > 8).mean()))))


if __name__ == '__main__':
  main()
