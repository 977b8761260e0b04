"""Pure-JAX ray caster for scenes of boxes, cylinders, spheres and capsules under a fixed camera.

It draws what MuJoCo's OpenGL renderer draws for a tabletop scene such as MetaWorld's Sawyer,
from pose data only (MJX's geom and site poses), so it jit-compiles and vmaps on the CPU and
the GPU alike:

- one fixed camera (MuJoCo's pinhole: the image's row 0 is the camera's top);
- a constant sky colour (MuJoCo draws a flat skybox texture unlit);
- a plane floor and the drawn primitives, each with one colour: its material colour times the
  mean of its texture (textures are not sampled: at 64 x 64 a texel pattern is below a pixel);
- fixed-function lighting: the headlight (ambient + diffuse along the view) and every
  directional light's Lambert diffuse and Blinn-Phong specular terms, with a shadow ray
  towards each light that casts shadows;
- mesh geoms drawn as a primitive fitted to the mesh's vertices (`fit_mesh`).

The scene constants come from the `mujoco.MjModel` (`make_scene`, read as envs/render.py
reads the walker's, through envs/raycast.py); the task passes per-frame poses.
`tests/test_metaworld_reach.py` compares the frames with MuJoCo's own renders.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import raycast
from envs.raycast import f32

FAR = raycast.FAR
BOX, CYLINDER, SPHERE, CAPSULE, ELLIPSOID = 0, 1, 2, 3, 4
_TYPES = {int(mujoco.mjtGeom.mjGEOM_BOX): BOX, int(mujoco.mjtGeom.mjGEOM_CYLINDER): CYLINDER,
          int(mujoco.mjtGeom.mjGEOM_SPHERE): SPHERE, int(mujoco.mjtGeom.mjGEOM_CAPSULE): CAPSULE,
          int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): ELLIPSOID}
MESH_FITS = ('ellipsoid', 'capsule', 'box')
# A mesh filling less of its bounding box than this is a frame (a table's legs and rails): a
# solid primitive would cover mostly empty space, so it is not drawn.
MIN_FILL = 0.1


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scene:
  """Constants of the drawn scene (a pytree). P primitives, ordered by kind; poses come per
  frame from the geom (`source` 0) or site (`source` 1) with index `index`, offset by
  `local_pos` / `local_mat` (a fitted mesh's frame inside its geom)."""
  kind: tuple = dataclasses.field(metadata=dict(static=True))  # P of BOX ... ELLIPSOID, sorted
  source: jax.Array        # [P] 0: a geom's pose, 1: a site's pose
  index: jax.Array         # [P] geom or site id
  local_pos: jax.Array     # [P, 3]
  local_mat: jax.Array     # [P, 3, 3]
  size: jax.Array          # [P, 3] MuJoCo's size convention of the kind
  rgb: jax.Array           # [P, 3]
  specular: jax.Array      # [P]
  shininess: jax.Array     # [P] OpenGL exponent (MuJoCo's shininess x 128)
  floor_centre: jax.Array  # [3] the floor rectangle's centre (a horizontal plane)
  floor_half: jax.Array    # [2] its half-extents in x and y (MuJoCo's plane size)
  floor_rgb: jax.Array     # [3]
  floor_specular: jax.Array
  floor_shininess: jax.Array
  sky_rgb: jax.Array       # [3]
  cam_pos: jax.Array       # [3]
  cam_mat: jax.Array       # [3, 3] columns: camera x (right), y (up), z (backward)
  tan_half_fovy: jax.Array
  light_dir: jax.Array     # [L, 3] directions the directional lights shine along
  light_diffuse: jax.Array  # [L, 3]
  light_specular: jax.Array  # [L, 3]
  shadow_light: jax.Array  # [S] indices of the lights that cast shadows (a shadow ray each)
  ambient: jax.Array       # [3] the headlight's and lights' ambient, summed
  head_diffuse: jax.Array  # [3]
  head_specular: jax.Array  # [3]


def mesh_fill(vertices: np.ndarray, faces: np.ndarray) -> float:
  """The mesh's volume (signed tetrahedra from the origin) over its bounding box's."""
  a, b, c = (vertices[faces[:, k]] for k in range(3))
  volume = abs(np.einsum('ij,ij->i', a, np.cross(b, c)).sum()) / 6.0
  return float(volume / np.prod(vertices.max(0) - vertices.min(0)))


def fit_mesh(vertices: np.ndarray, how: str):
  """(kind, local_pos, local_mat, size) of a primitive fitted to a mesh's vertices, given in
  its geom's frame (MuJoCo's mesh frame, aligned with the mesh's principal axes).

  'ellipsoid': semi-axes the bounding box's half-extents. 'box': the vertices' bounding box.
  'capsule': along the box's longest axis, radius the 80th
  percentile of the vertices' distance from that axis, the segment spanning the vertices'
  extent along it less the radius at each end."""
  lo, hi = vertices.min(0), vertices.max(0)
  centre = (lo + hi) / 2
  if how == 'box':
    return BOX, centre, np.eye(3), (hi - lo) / 2
  if how == 'ellipsoid':
    return ELLIPSOID, centre, np.eye(3), (hi - lo) / 2
  if how != 'capsule':
    raise ValueError(f'mesh fit must be one of {MESH_FITS}, got {how!r}')
  axis = int(np.argmax(hi - lo))
  others = [a for a in range(3) if a != axis]
  radial = np.linalg.norm(vertices[:, others] - centre[others], axis=1)
  radius = float(np.percentile(radial, 80))
  half = max(float(hi[axis] - lo[axis]) / 2 - radius, 0.0)
  # The capsule's axis is its local z: a frame whose third column is the box's `axis`.
  mat = np.eye(3)[:, [others[0], others[1], axis]]
  if np.linalg.det(mat) < 0:
    mat[:, 0] *= -1
  return CAPSULE, centre, mat, np.array([radius, half, 0.0])


def _drawn(group, alpha) -> bool:
  """MuJoCo's default visual options draw groups 0-2 and skip fully transparent elements."""
  return group <= 2 and alpha > 0


def _geom_colour(model, g: int):
  """(rgb, specular, shininess) of geom g."""
  return raycast.material(model, model.geom_rgba[g], model.geom_matid[g], textured=True)[:3]


def _geom_row(model, g: int, mesh_fit: str):
  """(kind, source 0, g, local_pos, local_mat, size, rgb, specular, shininess) of drawn geom
  g, None for a mesh too sparse to draw as a solid; ValueError for a type not drawn."""
  rgb, spec, shin = _geom_colour(model, g)
  gtype = int(model.geom_type[g])
  if gtype == int(mujoco.mjtGeom.mjGEOM_MESH):
    mid = model.geom_dataid[g]
    v0, f0 = model.mesh_vertadr[mid], model.mesh_faceadr[mid]
    verts = np.asarray(model.mesh_vert[v0:v0 + model.mesh_vertnum[mid]], np.float64)
    if mesh_fill(verts, model.mesh_face[f0:f0 + model.mesh_facenum[mid]]) < MIN_FILL:
      return None
    kind, pos, mat, size = fit_mesh(verts, mesh_fit)
  elif gtype in _TYPES:
    kind, pos, mat, size = _TYPES[gtype], np.zeros(3), np.eye(3), model.geom_size[g]
  else:
    raise ValueError(f'geom {g} ({model.geom(g).name!r}) has a type the ray caster lacks')
  return kind, 0, g, pos, mat, size, rgb, spec, shin


def _site_row(model, s: int):
  """The row of drawn site s (a sphere)."""
  if int(model.site_type[s]) != int(mujoco.mjtGeom.mjGEOM_SPHERE):
    raise ValueError(f'site {model.site(s).name!r}: only sphere sites are drawn')
  rgb, spec, shin, _ = raycast.material(model, model.site_rgba[s], model.site_matid[s],
                                        textured=True)
  return SPHERE, 1, s, np.zeros(3), np.eye(3), model.site_size[s], rgb, spec, shin


def _primitives(model, data, mesh_fit: str) -> dict:
  """The Scene's primitive columns and floor fields: every drawn geom and site, and the one
  floor plane."""
  rows, floors = [], []
  for g in range(model.ngeom):
    if not _drawn(model.geom_group[g], model.geom_rgba[g, 3]):
      continue
    if int(model.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_PLANE):
      floors.append(g)
    else:
      rows.append(_geom_row(model, g, mesh_fit))
  rows = [r for r in rows if r is not None]
  rows += [_site_row(model, s) for s in range(model.nsite)
           if _drawn(model.site_group[s], model.site_rgba[s, 3])]
  rows.sort(key=lambda r: r[0])             # by kind: each kind's solver runs on its own run
  if len(floors) != 1:
    raise ValueError(f'the scene needs one floor plane; it has {len(floors)}')
  g = floors[0]
  rgb, spec, shin = _geom_colour(model, g)
  col = lambda i, dt=np.float32: jnp.asarray(np.array([r[i] for r in rows]), dt)
  return dict(kind=tuple(int(r[0]) for r in rows), source=col(1, np.int32), index=col(2, np.int32),
              local_pos=col(3), local_mat=col(4), size=col(5), rgb=col(6), specular=col(7),
              shininess=col(8), floor_centre=f32(data.geom_xpos[g]),
              floor_half=f32(model.geom_size[g, :2]), floor_rgb=f32(rgb),
              floor_specular=f32(spec), floor_shininess=f32(shin))


def _camera_and_lights(model, data, camera: str) -> dict:
  """The Scene's fields of the fixed camera `camera`, the directional lights and the sky."""
  cam = raycast.camera_id(model, camera)
  if model.cam_mode[cam] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED or model.cam_bodyid[cam] != 0:
    raise ValueError(f'camera {camera!r} must be a fixed camera of the world body')
  lights = [i for i in range(model.nlight) if model.light_active[i]
            and model.light_type[i] == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL]
  if len(lights) != model.nlight:
    raise ValueError('the ray caster draws directional lights only')
  sky = raycast.skybox(model)
  return dict(
      sky_rgb=f32(np.zeros(3) if sky is None
                   else raycast.texture_pixels(model, sky).reshape(-1, 3).mean(0)),
      cam_pos=f32(data.cam_xpos[cam]), cam_mat=f32(data.cam_xmat[cam].reshape(3, 3)),
      tan_half_fovy=f32(raycast.tan_half_fovy(model, cam)),
      light_dir=f32(data.light_xdir[lights]), light_diffuse=f32(model.light_diffuse[lights]),
      light_specular=f32(model.light_specular[lights]),
      shadow_light=jnp.asarray(np.nonzero(model.light_castshadow[lights])[0], jnp.int32),
      ambient=f32(model.vis.headlight.ambient + model.light_ambient[lights].sum(0)),
      head_diffuse=f32(model.vis.headlight.diffuse),
      head_specular=f32(model.vis.headlight.specular))


def make_scene(model: mujoco.MjModel, camera: str, mesh_fit: str = 'ellipsoid') -> Scene:
  """Reads the scene from `model`: every drawn geom and site, the floor plane, the camera
  `camera` (a fixed one), the lights and the sky."""
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  return Scene(**_primitives(model, data, mesh_fit),
               **_camera_and_lights(model, data, camera))


def poses(scene: Scene, geom_xpos, geom_xmat, site_xpos, site_xmat):
  """World (pos [P, 3], mat [P, 3, 3]) of every primitive."""
  pos = jnp.where(scene.source[:, None] == 0, geom_xpos[scene.index], site_xpos[scene.index])
  mat = jnp.where(scene.source[:, None, None] == 0, geom_xmat[scene.index],
                  site_xmat[scene.index])
  return pos + jnp.einsum('pij,pj->pi', mat, scene.local_pos), mat @ scene.local_mat


def _quadratic(a, b, c):
  """The smaller root of a t^2 + 2 b t + c = 0, FAR where none is real or a = 0."""
  disc = b * b - a * c
  ok = (disc >= 0) & (a > 1e-12)
  return jnp.where(ok, (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.where(ok, a, 1.0), FAR)


EPS = 1e-6                  # hits at or before this distance are not entries


def _box(size, o, d):
  """(t, local normal) of a ray's entry into the box of half-extents `size`: slabs."""
  inv = 1.0 / jnp.where(jnp.abs(d) < 1e-12, 1e-12, d)
  t0, t1 = (-size - o) * inv, (size - o) * inv
  tn, tf = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
  t_enter, t_exit = tn.max(), tf.min()
  t = jnp.where((t_enter <= t_exit) & (t_enter > EPS), t_enter, FAR)
  return t, -jnp.sign(d) * (jnp.arange(3) == jnp.argmax(tn))


def _sphere(r, o, d):
  """(t, local normal) of a ray's entry into the sphere of radius r about the origin."""
  t = _quadratic(d @ d, o @ d, o @ o - r * r)
  t = jnp.where(t > EPS, t, FAR)
  return t, (o + t * d) / r


def _tube(r, h, o, d):
  """(t, local normal) of a ray's entry through the side of the radius-r tube about z,
  |z| <= h."""
  t = _quadratic(d[0] ** 2 + d[1] ** 2, o[0] * d[0] + o[1] * d[1], o[0] ** 2 + o[1] ** 2 - r * r)
  t = jnp.where((t > EPS) & (jnp.abs(o[2] + t * d[2]) <= h), t, FAR)
  p = o + t * d
  return t, jnp.array([p[0], p[1], 0.0]) / r


def _nearer(a, b):
  """The nearer of two (t, normal) hits."""
  return jnp.minimum(a[0], b[0]), jnp.where(a[0] <= b[0], a[1], b[1])


def _cylinder(r, h, o, d):
  """(t, local normal) of a ray's entry into the cylinder of radius r about z, |z| <= h: its
  side or the cap disc facing the ray's origin."""
  cap_z = jnp.where(o[2] > 0, h, -h)
  t = (cap_z - o[2]) / jnp.where(jnp.abs(d[2]) < 1e-12, 1e-12, d[2])
  p = o + t * d
  t = jnp.where((t > EPS) & (p[0] ** 2 + p[1] ** 2 <= r * r), t, FAR)
  return _nearer(_tube(r, h, o, d), (t, jnp.array([0.0, 0.0, 1.0]) * jnp.sign(cap_z)))


def _capsule(r, h, o, d):
  """(t, local normal) of a ray's entry into the capsule of radius r about the z segment
  |z| <= h: the tube, then the two end spheres."""
  ends = [_sphere(r, o - jnp.array([0.0, 0.0, sign]) * h, d) for sign in (1.0, -1.0)]
  return _nearer(_tube(r, h, o, d), _nearer(*ends))


def _ellipsoid(size, o, d):
  """(t, local normal) of a ray's entry into the ellipsoid of semi-axes `size`: a unit sphere
  after scaling by them."""
  inv_s = 1.0 / jnp.maximum(size, 1e-9)
  os_, ds = o * inv_s, d * inv_s
  t = _quadratic(ds @ ds, os_ @ ds, os_ @ os_ - 1.0)
  t = jnp.where(t > EPS, t, FAR)
  return t, (o + t * d) * inv_s * inv_s


# Entry distance and local normal of a ray (origin o, direction d, in the primitive's frame)
# into one primitive of MuJoCo's `size`, per kind; (FAR, any) on a miss or when the ray starts
# inside.
_HITS = {BOX: _box, CYLINDER: lambda s, o, d: _cylinder(s[0], s[1], o, d),
         SPHERE: lambda s, o, d: _sphere(s[0], o, d),
         CAPSULE: lambda s, o, d: _capsule(s[0], s[1], o, d), ELLIPSOID: _ellipsoid}


def _hit_all(kinds: tuple, size, o, d):
  """(t [P], local normal [P, 3]) of a ray into every primitive: the primitives are sorted by
  kind, so each run of one kind is vmapped through that kind's solver alone."""
  if list(kinds) != sorted(kinds):
    raise ValueError('Scene.kind must be sorted by kind, as make_scene orders the primitives')
  ts, ns, start = [], [], 0
  for kind in sorted(set(kinds)):
    end = start + kinds.count(kind)
    t, n = jax.vmap(_HITS[kind])(size[start:end], o[start:end], d[start:end])
    ts.append(t)
    ns.append(n)
    start = end
  return jnp.concatenate(ts), jnp.concatenate(ns)


def intersect(scene: Scene, pos, mat, origin, direction):
  """(distance [], primitive index [], world normal [3]) of the nearest primitive along one
  ray; distance FAR where it hits none."""
  o = jnp.einsum('pji,pj->pi', mat, origin - pos)        # into each primitive's frame
  d = jnp.einsum('pji,j->pi', mat, direction)
  t, n_local = _hit_all(scene.kind, scene.size, o, d)
  i = jnp.argmin(t)
  n = mat[i] @ n_local[i]
  return t[i], i, n / jnp.maximum(jnp.linalg.norm(n), 1e-12)


def _shade(scene, rgb, specular, shininess, p, n, ray, shadowed):
  """MuJoCo's fixed-function colour of a surface point: ambient, the headlight (diffuse along
  the view) and each directional light's diffuse and Blinn-Phong specular terms. As OpenGL's
  default (non-local) viewer, the lighting's view direction is the camera's axis, the same
  for every pixel."""
  n = jnp.where(n @ ray > 0, -n, n)                      # light the side facing the camera
  view = -scene.cam_mat[:, 2]
  head = jnp.abs(n @ view)
  colour = rgb * (scene.ambient + scene.head_diffuse * head)
  half_head = -view
  colour += specular * scene.head_specular * jnp.maximum(n @ half_head, 0) ** shininess
  to_light = -scene.light_dir                            # [L, 3]
  lam = jnp.maximum(to_light @ n, 0.0) * (1.0 - shadowed)
  colour += rgb * (lam[:, None] * scene.light_diffuse).sum(0)
  half = to_light - view
  half = half / jnp.linalg.norm(half, axis=-1, keepdims=True)
  spec = jnp.maximum(half @ n, 0.0) ** shininess * (lam > 0) * (1.0 - shadowed)
  colour += specular * (spec[:, None] * scene.light_specular).sum(0)
  return colour


def render_mask(scene: Scene, size: int, geom_xpos, geom_xmat, site_xpos, site_xmat):
  """(uint8 rgb [size, size, 3], primitive index [size, size], -1 for floor and sky)."""
  pos, mat = poses(scene, geom_xpos, geom_xmat, site_xpos, site_xmat)
  rays = raycast.pixel_rays(scene.cam_mat, scene.tan_half_fovy, size)
  origin = scene.cam_pos

  def pixel(rd):
    t, i, n = intersect(scene, pos, mat, origin, rd)
    floor_t = (scene.floor_centre[2] - origin[2]) / jnp.where(rd[2] < 0, rd[2], -1.0)
    on_floor = jnp.abs(origin[:2] + floor_t * rd[:2] - scene.floor_centre[:2]) <= scene.floor_half
    floor_t = jnp.where((rd[2] < 0) & on_floor.all(), floor_t, FAR)
    hit_floor = floor_t < t
    t_hit = jnp.minimum(t, floor_t)
    p = origin + t_hit * rd
    normal = jnp.where(hit_floor, jnp.array([0.0, 0.0, 1.0]), n)
    rgb = jnp.where(hit_floor, scene.floor_rgb, scene.rgb[i])
    spec = jnp.where(hit_floor, scene.floor_specular, scene.specular[i])
    shin = jnp.where(hit_floor, scene.floor_shininess, scene.shininess[i])
    start = p + normal * jnp.where(normal @ rd > 0, -1e-4, 1e-4)
    dirs = scene.light_dir[scene.shadow_light]
    blocked = jax.vmap(lambda ld: intersect(scene, pos, mat, start, -ld)[0] < FAR)(dirs)
    shadowed = jnp.zeros(len(scene.light_dir)).at[scene.shadow_light].set(
        blocked.astype(jnp.float32))
    colour = _shade(scene, rgb, spec, shin, p, normal, rd, shadowed)
    sky = t_hit >= FAR
    colour = jnp.where(sky, scene.sky_rgb, colour)
    index = jnp.where(sky | hit_floor, -1, i)
    return colour, index

  colour, index = jax.vmap(pixel)(rays)
  image = jnp.clip(jnp.round(colour * 255.0), 0, 255).astype(jnp.uint8)
  return image.reshape(size, size, 3), index.reshape(size, size)


def render(scene: Scene, size: int, geom_xpos, geom_xmat, site_xpos, site_xmat):
  """uint8 [size, size, 3] pixels of one frame."""
  return render_mask(scene, size, geom_xpos, geom_xmat, site_xpos, site_xmat)[0]
