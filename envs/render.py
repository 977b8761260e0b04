"""Pure-JAX analytic ray caster for the walker scene (a floor plane and capsules).

It draws what MuJoCo's OpenGL renderer draws for DMC's walker, from MJX pose data only, so it
jit-compiles, vmaps and scans on the CPU and the GPU alike (no host callback, no OpenGL):

- the camera and the spot light follow the subtree centre of mass (MuJoCo's `trackcom`);
- a gradient sky as a function of ray elevation only (the skybox's random white dots are left out);
- the floor rectangle with its checker texture; outside it the sky shows;
- every capsule in its material colour; fixed-function Blinn-Phong lighting from the headlight
  (a directional light along the view) and the spot light (cutoff and exponent);
- optionally a shadow ray towards the spot light and the floor's planar reflection of the
  walker (MuJoCo blends the mirrored scene under the floor with the floor's reflectance);
- optionally `supersample` x `supersample` rays per pixel, averaged (MuJoCo renders offscreen
  with 4x multisampling, so 2 matches its anti-aliased edges).

The scene constants are read from the `mujoco.MjModel` (one source of truth: the XML), through
envs/raycast.py as envs/render_primitives.py reads MetaWorld's. A few
constants of MuJoCo's GL pipeline that the model does not carry (the sky gradient's profile) were
fitted to MuJoCo's own frames; `tests/test_render.py` checks the result against
`mujoco.Renderer`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import raycast
from envs.raycast import dot, f32, normalize

FAR = raycast.FAR


@dataclasses.dataclass(frozen=True)
class RenderOptions:
  image_size: int = 64
  camera: str = 'side'
  shadows: bool = True
  reflection: bool = True
  supersample: int = 1


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scene:
  """Constant scene data read from the model, as arrays (a pytree, so it can close over jit)."""
  capsule_ids: jax.Array        # [G] geom ids of the capsules drawn
  capsule_radius: jax.Array     # [G]
  capsule_half: jax.Array       # [G] half-lengths along the geom's z axis
  capsule_rgb: jax.Array        # [G, 3]
  capsule_specular: jax.Array   # [G]
  capsule_shininess: jax.Array  # [G] OpenGL exponent (MuJoCo's shininess x 128)
  track_body: jax.Array         # [] body whose subtree COM the camera and light follow
  cam_offset: jax.Array         # [3] camera position minus subtree COM (trackcom)
  cam_mat: jax.Array            # [3, 3] camera frame, columns are its x, y, z axes
  tan_half_fovy: jax.Array      # []
  light_offset: jax.Array       # [3] spot light position minus subtree COM
  light_dir: jax.Array          # [3]
  light_cos_cutoff: jax.Array   # []
  light_exponent: jax.Array     # []
  light_diffuse: jax.Array      # [3]
  light_specular: jax.Array     # [3]
  light_ambient: jax.Array      # [3]
  head_ambient: jax.Array       # [3]
  head_diffuse: jax.Array       # [3]
  head_specular: jax.Array      # [3]
  floor_lo: jax.Array           # [2] x, y corners of the floor rectangle
  floor_hi: jax.Array           # [2]
  checker_rgb1: jax.Array       # [3]
  checker_rgb2: jax.Array       # [3]
  checker_period: jax.Array     # [] metres per texture repeat (two checks)
  floor_specular: jax.Array     # []
  floor_shininess: jax.Array    # []
  floor_reflectance: jax.Array  # []
  sky_table: jax.Array          # [181, 3] skybox colour per degree of elevation, -90..90


def _sky_table(model: mujoco.MjModel) -> np.ndarray:
  """Skybox colour as a function of elevation, sampled from the model's own cube texture.

  The builtin gradient depends on elevation only; its random white dots are averaged in over
  a window of texels, as the renderer's texture filtering does at 64 x 64. Faces are stored
  +x, -x, +y (up), -y (down), +z, -z as MuJoCo lays out skybox textures; rows run from the
  top of each face.
  """
  sky = raycast.skybox(model)
  if sky is None:
    return np.zeros((181, 3))
  tex = raycast.texture_pixels(model, sky)
  size = tex.shape[1]
  faces = tex.reshape(6, size, size, 3)
  table = np.zeros((181, 3))
  for i, el in enumerate(np.deg2rad(np.arange(-90, 91))):
    if abs(el) <= np.pi / 4:
      face, v = faces[0], np.tan(el)                  # side face, centre column: v = tan(el)
    else:
      face = faces[2] if el > 0 else faces[3]         # top / bottom face: v = cot(|el|)
      v = 1.0 / np.tan(abs(el))
    row = int(round((1.0 - v) / 2.0 * (size - 1)))
    r0, r1 = max(0, row - 8), min(size, row + 9)
    c0 = size // 2 - 40
    table[i] = face[r0:r1, c0:c0 + 81].reshape(-1, 3).mean(axis=0)
  return table


def _geom_material(model: mujoco.MjModel, g: int):
  return raycast.material(model, model.geom_rgba[g], model.geom_matid[g])


def _camera_and_light(model: mujoco.MjModel, camera: str) -> dict:
  """The trackcom camera's and the spot light's fields of the Scene. Trackcom offsets are the
  world offsets from the subtree COM at qpos0."""
  cam = raycast.camera_id(model, camera)
  if model.cam_mode[cam] != mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM:
    raise ValueError(f'camera {camera!r} must use mode="trackcom"')
  if model.nlight != 1:
    raise ValueError(f'the walker scene has one spot light; this model has {model.nlight}')
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  body = model.cam_bodyid[cam]
  vis = model.vis.headlight
  return dict(
      track_body=jnp.asarray(np.int32(body)),
      cam_offset=f32(data.cam_xpos[cam] - data.subtree_com[body]),
      cam_mat=f32(data.cam_xmat[cam].reshape(3, 3)),
      tan_half_fovy=f32(raycast.tan_half_fovy(model, cam)),
      light_offset=f32(data.light_xpos[0] - data.subtree_com[model.light_bodyid[0]]),
      light_dir=f32(model.light_dir0[0] / np.linalg.norm(model.light_dir0[0])),
      light_cos_cutoff=f32(np.cos(np.deg2rad(model.light_cutoff[0]))),
      light_exponent=f32(model.light_exponent[0]),
      light_diffuse=f32(model.light_diffuse[0]),
      light_specular=f32(model.light_specular[0]),
      light_ambient=f32(model.light_ambient[0]),
      head_ambient=f32(vis.ambient), head_diffuse=f32(vis.diffuse),
      head_specular=f32(vis.specular))


def _floor(model: mujoco.MjModel) -> dict:
  """The floor plane's fields of the Scene: its rectangle and its checker material."""
  planes = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE]
  if len(planes) != 1:
    raise ValueError(f'the walker scene has one floor plane; this model has {len(planes)}')
  floor = planes[0]
  rgb, specular, shininess, reflectance = _geom_material(model, floor)
  mat = model.geom_matid[floor]
  checker = raycast.texture_pixels(model, model.mat_texid[mat, mujoco.mjtTextureRole.mjTEXROLE_RGB])
  # The checker builtin is a 2 x 2 pattern: rgb1 in two opposite quadrants, rgb2 in the others.
  h, w = checker.shape[:2]
  half = np.array([model.geom_size[floor, 0], model.geom_size[floor, 1]])
  centre = model.geom_pos[floor, :2]
  return dict(
      floor_lo=f32(centre - half), floor_hi=f32(centre + half),
      checker_rgb1=f32(checker[h // 4, w // 4] * rgb),
      checker_rgb2=f32(checker[h // 4, 3 * w // 4] * rgb),
      checker_period=f32(2.0 / model.mat_texrepeat[mat, 0]),
      floor_specular=f32(specular), floor_shininess=f32(shininess),
      floor_reflectance=f32(reflectance))


def _capsules(model: mujoco.MjModel) -> dict:
  """Every capsule's fields of the Scene."""
  ids = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
  mats = [_geom_material(model, g) for g in ids]
  return dict(
      capsule_ids=jnp.asarray(np.array(ids, dtype=np.int32)),
      capsule_radius=f32(model.geom_size[ids, 0]),
      capsule_half=f32(model.geom_size[ids, 1]),
      capsule_rgb=f32([m[0] for m in mats]),
      capsule_specular=f32([m[1] for m in mats]),
      capsule_shininess=f32([m[2] for m in mats]))


def make_scene(model: mujoco.MjModel, options: RenderOptions) -> Scene:
  """Reads every constant the ray caster needs from `model`."""
  return Scene(**_capsules(model), **_camera_and_light(model, options.camera), **_floor(model),
               sky_table=f32(_sky_table(model)))


def _capsule_hits(origin, rd, a, b, radius, t_min):
  """Ray parameter t [P, G] of the first hit of rays from one shared `origin` [3] along unit
  directions rd [P, 3] with capsules [G] (segments a-b [G, 3], radius [G]), FAR where a ray
  misses or its entry lies at or before t_min (a scalar or [P, 1]).

  Every ray of a pass starts at the same point (the camera; the spot light for shadow rays,
  cast towards the shaded points), so each product with the origin is one number per capsule
  and only the terms with the direction are computed per ray.
  """
  ba, oa = b - a, origin - a                          # [G, 3]
  rd_ = rd[:, None, :]
  return capsule_entry(dot(ba, ba), dot(ba, oa), dot(oa, oa), radius * radius,
                       dot(rd_, ba[None]), dot(rd_, oa[None]), t_min)


def capsule_entry(baba, baoa, oaoa, r2, bard, rdoa, t_min):
  """The ray-capsule solve from the ray's and the capsule's dot products, elementwise (so both
  this module's [P, G] arrays and render_pallas.py's per-capsule tiles use it): with
  ba = b - a, oa = origin - a and rd the unit direction, baba = ba.ba, baoa = ba.oa,
  oaoa = oa.oa, r2 = radius^2, bard = rd.ba, rdoa = rd.oa. Returns t of the first entry,
  FAR where the ray misses or enters at or before t_min."""
  qc = baba * oaoa - baoa * baoa - r2 * baba
  qa = baba - bard * bard
  qb = baba * rdoa - baoa * bard
  disc = qb * qb - qa * qc
  t_body = (-qb - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.where(qa > 1e-12, qa, 1e-12)
  y = baoa + t_body * bard
  body_ok = (disc >= 0) & (y > 0) & (y < baba) & (qa > 1e-12)
  # Otherwise the ray may hit one of the two end spheres: a's where y <= 0, else b's
  # (origin - b = oa - ba, so rd . (origin - b) = rdoa - bard).
  at_a = y <= 0
  sb = jnp.where(at_a, rdoa, rdoa - bard)
  sc = jnp.where(at_a, oaoa, oaoa - 2.0 * baoa + baba) - r2
  sdisc = sb * sb - sc
  t_cap = -sb - jnp.sqrt(jnp.maximum(sdisc, 0.0))
  t = jnp.where(body_ok, t_body, jnp.where(sdisc > 0, t_cap, FAR))
  return jnp.where(t > t_min, t, FAR)


def _nearest_capsule(origin, rd, a, b, radius, t_min):
  """The nearest hit t [P] (FAR for none) and its capsule's index [P]."""
  t = _capsule_hits(origin, rd, a, b, radius, t_min)
  return jnp.min(t, axis=-1), jnp.argmin(t, axis=-1)


def _blocked(origin, rd, dist, a, b, radius, own):
  """Whether a capsule other than `own` [P] (-1: none) is entered before `dist` [P] along
  the rays."""
  t = _capsule_hits(origin, rd, a, b, radius, 1e-4)
  t = jnp.where(jnp.arange(radius.shape[0]) == own[:, None], FAR, t)
  return jnp.min(t, axis=-1) < dist - 1e-4


def _capsule_normal(p, a, b, radius):
  ba = b - a
  h = jnp.clip(dot(p - a, ba) / jnp.maximum(dot(ba, ba), 1e-12), 0.0, 1.0)
  return (p - a - h[..., None] * ba) / radius[..., None]


def _blinn_phong(n, l, v, diffuse, specular, shininess, light_diffuse, light_specular):
  """One light's diffuse + specular term of the fixed-function OpenGL model."""
  ndl = dot(n, l)
  h = normalize(l + v)
  ndh = jnp.maximum(dot(n, h), 0.0)
  spec = jnp.where(ndl > 0, jnp.power(ndh, shininess), 0.0)
  return (jnp.maximum(ndl, 0.0)[..., None] * light_diffuse * diffuse
          + (spec * specular)[..., None] * light_specular)


def _spot(scene, p, light_pos):
  """Direction to the spot light and its cone factor at points p."""
  to_light = normalize(light_pos - p)
  cos_angle = dot(-to_light, scene.light_dir)
  cone = jnp.where(cos_angle >= scene.light_cos_cutoff,
                   jnp.power(jnp.maximum(cos_angle, 0.0), scene.light_exponent), 0.0)
  return to_light, cone


def _shade(scene, p, n, v, diffuse, specular, shininess, light_pos, head_dir, shadowed):
  """Colour of surface points lit by the headlight and the (possibly shadowed) spot light."""
  color = (scene.head_ambient + scene.light_ambient) * diffuse
  color += _blinn_phong(n, head_dir, v, diffuse, specular, shininess,
                        scene.head_diffuse, scene.head_specular)
  to_light, cone = _spot(scene, p, light_pos)
  spot = _blinn_phong(n, to_light, v, diffuse, specular, shininess,
                      scene.light_diffuse, scene.light_specular)
  lit = cone * (1.0 - shadowed)
  return color + lit[..., None] * spot


def sky_colour(scene, rd):
  """Skybox colour of unit directions [P, 3], linear between whole degrees of elevation."""
  el = jnp.degrees(jnp.arcsin(jnp.clip(rd[:, 2], -1.0, 1.0))) + 90.0
  lo = jnp.clip(jnp.floor(el), 0, 179).astype(jnp.int32)
  frac = (el - lo)[:, None]
  return (1.0 - frac) * scene.sky_table[lo] + frac * scene.sky_table[lo + 1]


def camera_rays(scene: Scene, size: int, supersample: int, subtree_com):
  """The camera position [3], the primary rays' unit directions [P, 3] in the world (P = size^2
  x supersample^2, row-major from the top), and the tracked COM."""
  com = subtree_com[scene.track_body]
  rd = raycast.pixel_rays(scene.cam_mat, scene.tan_half_fovy, size * supersample)
  return com + scene.cam_offset, rd, com


def capsule_segments(scene: Scene, geom_xpos, geom_xmat):
  """End points a, b [G, 3] of every drawn capsule's segment."""
  centre = geom_xpos[scene.capsule_ids]
  half = scene.capsule_half[:, None] * geom_xmat[scene.capsule_ids][:, :, 2]
  return centre - half, centre + half


class _Frame(NamedTuple):
  """One world's per-frame quantities: the camera position, the spot light's position, the
  headlight's direction, the capsules' segments a-b and radii, and whether shadows are cast."""
  ro: jax.Array
  light_pos: jax.Array
  head_dir: jax.Array
  a: jax.Array
  b: jax.Array
  radius: jax.Array
  shadows: bool


def _occluded(f: _Frame, points, own):
  """1 where a capsule lies between points [P, 3] and the spot light. The shadow rays are cast
  from the light towards the points, so that they share one origin. A point's own capsule
  (`own` [P], -1 for the floor) is left out: a convex body shadows only its own back faces,
  which the spot light does not reach anyway, and a ray from the light that grazes the body
  would enter it just before the point through rounding."""
  if not f.shadows:
    return jnp.zeros(points.shape[:-1])
  to_point = points - f.light_pos
  dist = jnp.sqrt(dot(to_point, to_point))
  return _blocked(f.light_pos, to_point / dist[..., None], dist, f.a, f.b, f.radius,
                  own).astype(jnp.float32)


def _floor_hits(scene: Scene, ro, rd):
  """(t [P] of the floor rectangle along the rays, FAR off it; the points on the floor plane;
  which rays meet the rectangle)."""
  t_floor = jnp.where(rd[:, 2] < -1e-6, -ro[2] / jnp.minimum(rd[:, 2], -1e-6), FAR)
  pf = ro + t_floor[:, None] * rd
  on_floor = (t_floor < FAR) & jnp.all((pf[:, :2] >= scene.floor_lo)
                                       & (pf[:, :2] <= scene.floor_hi), -1)
  return jnp.where(on_floor, t_floor, FAR), pf, on_floor


def _primary(scene: Scene, f: _Frame, rd, t_floor, pf):
  """(colour [P, 3], which rays see a capsule before the floor). Each pixel shades one
  surface, the capsule or the floor it sees: one shadow ray and one lighting pass per pixel
  (shading both and choosing after cost twice the shadow rays)."""
  t_cap, idx = _nearest_capsule(f.ro, rd, f.a, f.b, f.radius, 1e-4)
  hit_cap = t_cap < t_floor
  check = (jnp.floor(pf[:, 0] / (0.5 * scene.checker_period))
           + jnp.floor(pf[:, 1] / (0.5 * scene.checker_period))) % 2
  albedo = jnp.where((check == 0)[:, None], scene.checker_rgb1, scene.checker_rgb2)
  pc = f.ro + t_cap[:, None] * rd
  p = jnp.where(hit_cap[:, None], pc, pf)
  up = jnp.array([0.0, 0.0, 1.0])
  nrm = jnp.where(hit_cap[:, None], _capsule_normal(pc, f.a[idx], f.b[idx], f.radius[idx]), up)
  pick = lambda cap, floor: jnp.where(hit_cap.reshape(hit_cap.shape + (1,) * (cap.ndim - 1)),
                                      cap, floor)
  color = _shade(scene, p, nrm, -rd, pick(scene.capsule_rgb[idx], albedo),
                 pick(scene.capsule_specular[idx], scene.floor_specular),
                 pick(scene.capsule_shininess[idx], scene.floor_shininess),
                 f.light_pos, f.head_dir, _occluded(f, p, jnp.where(hit_cap, idx, -1)))
  return color, hit_cap


def _reflected(scene: Scene, f: _Frame, rd, t_floor, hit_cap, color):
  """`color` with the floor's planar reflection blended in. A ray reflected at the floor sees
  what the straight ray from the camera sees of the walker mirrored in the floor plane
  (z = 0), beyond the floor: rays from the camera again. Where no capsule is mirrored the
  floor keeps its own colour (MuJoCo's frames show no sky in the floor)."""
  flip = jnp.array([1.0, 1.0, -1.0])
  t_m, idx = _nearest_capsule(f.ro, rd, f.a * flip, f.b * flip, f.radius, t_floor[:, None])
  pm = (f.ro + t_m[:, None] * rd) * flip            # the real point the reflected ray meets
  nrm = _capsule_normal(pm, f.a[idx], f.b[idx], f.radius[idx])
  mirrored = _shade(scene, pm, nrm, -(rd * flip), scene.capsule_rgb[idx],
                    scene.capsule_specular[idx], scene.capsule_shininess[idx], f.light_pos,
                    f.head_dir, _occluded(f, pm, idx))
  mirror = (~hit_cap & (t_m < FAR))[:, None]
  return jnp.where(mirror, (1.0 - scene.floor_reflectance) * jnp.clip(color, 0.0, 1.0)
                   + scene.floor_reflectance * jnp.clip(mirrored, 0.0, 1.0), color)


def render(scene: Scene, options: RenderOptions, geom_xpos, geom_xmat, subtree_com):
  """Renders one frame, uint8 [size, size, 3], from MJX pose data of one world: capsules, then
  the floor (with the walker's reflection), then the sky.

  geom_xpos [ngeom, 3], geom_xmat [ngeom, 3, 3], subtree_com [nbody, 3] (as in mjx.Data).
  """
  size, ss = options.image_size, options.supersample
  ro, rd, com = camera_rays(scene, size, ss, subtree_com)
  a, b = capsule_segments(scene, geom_xpos, geom_xmat)
  # The headlight points towards the viewer: light along the view.
  f = _Frame(ro, com + scene.light_offset, scene.cam_mat[:, 2], a, b, scene.capsule_radius,
             options.shadows)
  t_floor, pf, on_floor = _floor_hits(scene, ro, rd)
  color, hit_cap = _primary(scene, f, rd, t_floor, pf)
  if options.reflection:
    color = _reflected(scene, f, rd, t_floor, hit_cap, color)
  color = jnp.where((hit_cap | on_floor)[:, None], color, sky_colour(scene, rd))
  color = jnp.clip(color, 0.0, 1.0).reshape(size, ss, size, ss, 3).mean(axis=(1, 3))
  return (color * 255.0 + 0.5).astype(jnp.uint8)


def silhouette(scene: Scene, options: RenderOptions, geom_xpos, geom_xmat, subtree_com):
  """Boolean [size, size]: which pixel centres see a capsule first (the walker's mask)."""
  size = options.image_size
  ro, rd, _ = camera_rays(scene, size, 1, subtree_com)
  a, b = capsule_segments(scene, geom_xpos, geom_xmat)
  t, _ = _nearest_capsule(ro, rd, a, b, scene.capsule_radius, 1e-4)
  return (t < FAR).reshape(size, size)
