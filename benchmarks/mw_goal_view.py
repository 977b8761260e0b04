"""What a MetaWorld Reach agent can see of its goal in the 64x64 `corner2` frame.

python benchmarks/mw_goal_view.py                 # 20,000 goals drawn as reset draws them
python benchmarks/mw_goal_view.py --goals 2000

The goal is a 2 cm sphere floating in a 20 x 10 x 25 cm box, seen from one camera. Its image is
a dot of a pixel or two; where it lies in the image fixes a ray from the camera, not a point,
and little in the frame says where on the ray the goal is (in our render the goal, its shadow
included, changes 1-2 pixels; its size barely changes with depth). This prints, for goals
drawn by the env's own reset:

- the sphere's diameter in pixels at its distance from the camera (pinhole: d f / z, f the
  focal length in pixels from the camera's fovy);
- the length of the ray segment inside the goal box (the goal's depth, as far as the image
  tells it);
- the share of episodes a hand would succeed in (within 5 cm, MetaWorld's success) if it knew
  the goal's ray but not its depth and stood at the middle of the ray's segment in the box, and
  if it knew nothing and stood at the box's centre.

Geometry only: no agent, no GPU. Each line is one JSON object.
"""

import argparse
import json
import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from envs import metaworld_reach as mw  # noqa: E402


def camera(scene, size: int) -> tuple:
  """(world position, focal length in pixels) of the camera a frame of `size` pixels is drawn
  from: the env's render_primitives.Scene."""
  return (np.asarray(scene.cam_pos, np.float64),
          size / 2 / float(scene.tan_half_fovy))


def ray_segments(cam, goals, lo, hi) -> np.ndarray:
  """[N, 2] entry and exit distances from `cam` of the rays through `goals` in the box [lo, hi]
  (slab method; every goal is inside the box, so every ray meets it)."""
  u = goals - cam
  u /= np.linalg.norm(u, axis=1, keepdims=True)
  with np.errstate(divide='ignore'):
    t0, t1 = (lo - cam) / u, (hi - cam) / u
  return np.stack([np.minimum(t0, t1).max(1), np.maximum(t0, t1).min(1)], 1)


def view(goals: np.ndarray, cam: np.ndarray, focal: float, sphere_radius: float) -> dict:
  """The figures of the module docstring for goals [N, 3], the camera and the goal's radius."""
  lo, hi = np.asarray(mw.GOAL_LOW), np.asarray(mw.GOAL_HIGH)
  depth = np.linalg.norm(goals - cam, axis=1)
  seg = ray_segments(cam, goals, lo, hi)
  radius = mw.TARGET_RADIUS
  return {'goals': len(goals),
          'sphere_diameter_px_median': float(np.median(2 * sphere_radius * focal / depth)),
          'camera_distance_m_median': float(np.median(depth)),
          'ray_segment_m': {q: float(np.percentile(seg[:, 1] - seg[:, 0], p))
                            for q, p in (('p10', 10), ('median', 50), ('p90', 90))},
          'success_ray_known_depth_unknown': float(np.mean(np.abs(depth - seg.mean(1)) <= radius)),
          'success_goal_unknown_box_centre': float(np.mean(
              np.linalg.norm(goals - (lo + hi) / 2, axis=1) <= radius))}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument('--goals', type=int, default=20_000)
  p.add_argument('--seed', type=int, default=0)
  args = p.parse_args(argv)
  if args.goals < 1:
    p.error(f'--goals must be >= 1, got {args.goals}')
  env = mw.MetaWorldReach()
  keys = jax.random.split(jax.random.PRNGKey(args.seed), args.goals)
  _, goals = jax.jit(jax.vmap(env.sample_obj_goal))(keys)
  cam, focal = camera(env.scene, env.image_size)
  radius = float(env.mj_model.site('goal').size[0])
  print(json.dumps(view(np.asarray(goals, np.float64), cam, focal, radius)))
  return 0


if __name__ == '__main__':
  sys.exit(main())
