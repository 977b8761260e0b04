"""What the two array-code ray casters share: reading a camera, materials and textures from a
`mujoco.MjModel`, and the pixel rays of MuJoCo's pinhole camera.

envs/render.py draws the walker's scene (capsules on a checkered floor under a spot light,
with shadows and the floor's reflection); envs/render_primitives.py draws tabletop scenes
(boxes, cylinders, spheres, capsules, ellipsoids under directional lights). Both read the
scene's constants here, the same way, and cast one ray per pixel from `pixel_rays`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

FAR = 1e6


def f32(x):
  """A float32 device array of a scene constant (numbers, lists or NumPy arrays)."""
  return jnp.asarray(np.asarray(x, dtype=np.float32))


def dot(a, b):
  """Dot product over the last axis (3 wide), written out as products and sums: a reduction
  would end XLA's fusion and send each [rays, primitives] intermediate to memory."""
  return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def normalize(v):
  return v * jax.lax.rsqrt(jnp.maximum(dot(v, v), 1e-20))[..., None]


def camera_id(model: mujoco.MjModel, name: str) -> int:
  """The id of camera `name`; ValueError naming the model's cameras where it has none."""
  cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
  if cam < 0:
    names = [model.camera(i).name for i in range(model.ncam)]
    raise ValueError(f'camera {name!r} not in the model; known: {names}')
  return cam


def tan_half_fovy(model: mujoco.MjModel, cam: int) -> float:
  return float(np.tan(np.deg2rad(model.cam_fovy[cam]) / 2))


def pixel_rays(cam_mat, tan_half: float, n: int):
  """Unit directions [n * n, 3] in the world of the rays through an n x n square image's pixel
  centres, row-major from the top: MuJoCo's pinhole camera, whose frame `cam_mat` [3, 3] has
  columns x (right), y (up), z (backward)."""
  c = (jnp.arange(n, dtype=jnp.float32) + 0.5) / n * 2.0 - 1.0
  x = c[None, :] * tan_half                       # square image: aspect 1
  y = -c[:, None] * tan_half
  d = normalize(jnp.stack(jnp.broadcast_arrays(x, y, -jnp.ones_like(x)), axis=-1).reshape(-1, 3))
  # d @ cam_mat.T written out: a matmul would run on TF32 tensor cores on GPUs.
  return d[:, :1] * cam_mat[:, 0] + d[:, 1:2] * cam_mat[:, 1] + d[:, 2:] * cam_mat[:, 2]


def texture_pixels(model: mujoco.MjModel, texid: int) -> np.ndarray:
  """Texture `texid`'s rgb pixels in [0, 1], [height, width, 3] (a cube map's faces stacked)."""
  adr, w, h = model.tex_adr[texid], model.tex_width[texid], model.tex_height[texid]
  nch = model.tex_nchannel[texid]
  data = model.tex_data[adr:adr + w * h * nch].reshape(h, w, nch)[..., :3].astype(np.float64)
  return data / 255.0


def skybox(model: mujoco.MjModel) -> int | None:
  """The id of the model's skybox texture, None where it has none."""
  sky = [t for t in range(model.ntex) if model.tex_type[t] == mujoco.mjtTexture.mjTEXTURE_SKYBOX]
  return sky[0] if sky else None


def material(model: mujoco.MjModel, rgba, matid: int, textured: bool = False):
  """(rgb, specular, shininess as the OpenGL exponent: MuJoCo's x 128, reflectance) of a geom
  or site with colour `rgba` and material `matid` (-1: none). MuJoCo draws the material's
  colour where there is one, else the element's rgba; with `textured` the colour is also
  multiplied by the mean of the material's rgb texture (at 64 x 64 a texel pattern is below a
  pixel)."""
  if matid < 0:
    return np.asarray(rgba[:3], np.float64), 0.5, 0.5 * 128, 0.0
  rgb = model.mat_rgba[matid, :3].astype(np.float64)
  tex = model.mat_texid[matid, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)]
  if textured and tex >= 0:
    rgb = rgb * texture_pixels(model, tex).reshape(-1, 3).mean(0)
  return (rgb, float(model.mat_specular[matid]), float(model.mat_shininess[matid]) * 128,
          float(model.mat_reflectance[matid]))
