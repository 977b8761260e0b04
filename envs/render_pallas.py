"""The walker's ray caster (envs/render.py) as one Pallas kernel per tile of pixels.

envs/render.py writes the ray caster as array code; XLA splits it into some 26 GPU kernels
whose per-pixel float32 intermediates go through HBM: 1,462 MB written per 2,048 frames of
25 MB (BENCHMARKS.md, "Environment and render"). Here every pixel's whole shading
stays in registers: a program reads its tile's ray directions and sky colours and one frame's
capsule segments (a few hundred bytes), and writes the tile's uint8 colours and nothing else.

The function is render.py's, step for step (the same formulas in the same order; the parity
test compares the two). What differs is only the form Triton needs:

- vectors are tuples of three [T] arrays (Triton tensors have power-of-two shapes, so no
  trailing axis of 3);
- the seven capsules are a Python loop unrolled into the kernel; the nearest hit carries its
  capsule's constants along with `where` instead of gathering them by index afterwards;
- the camera keeps its orientation (MuJoCo's `trackcom` only translates it), so the primary
  ray directions and the sky colour each pixel sees are the same for every frame: they are
  computed once, here on the host, and read by the kernel.

On the CPU the kernel runs in Pallas' interpret mode (slow; for tests), chosen per lowering
platform with `lax.platform_dependent`, so the same function serves both; on a GPU it is a
Triton kernel. Supersampling is render.py's alone (RenderOptions.supersample must be 1 here).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from envs import render as render_lib

FAR = render_lib.FAR
# Pixels per program: one per thread at 4 warps (156 registers, no spills:
# benchmarks/profiling/gpu_hlo.py --ptxas).
TILE = 128
NUM_WARPS = 4


def _concrete(x, name):
  try:
    return np.asarray(x)
  except jax.errors.TracerArrayConversionError:
    raise ValueError(f"render backend 'pallas' bakes the scene's constants into its kernel; "
                     f'Scene.{name} is traced here (close over the scene instead of passing it '
                     f'to jit as an argument)') from None


def _scene_constants(scene: render_lib.Scene) -> dict:
  """The scene as Python floats (tuples for vectors), to be baked into the kernel."""
  out = {}
  for field in scene.__dataclass_fields__:
    value = _concrete(getattr(scene, field), field)
    out[field] = value.item() if value.ndim == 0 else value.tolist()
  return out


def _pixel_constants(scene: render_lib.Scene, size: int, pixels: int) -> tuple:
  """Primary ray directions (x, y, z) and sky colours (r, g, b) per pixel, each [pixels]
  (padded past size * size with a downward ray and black)."""
  # Eager even under jit: these are constants of the kernel, not traced values.
  with jax.ensure_compile_time_eval():
    com = jnp.zeros((int(_concrete(scene.track_body, 'track_body')) + 1, 3), jnp.float32)
    _, rd, _ = render_lib.camera_rays(scene, size, 1, com)
    sky = render_lib.sky_colour(scene, rd)
  rd, sky = np.asarray(rd, np.float32), np.asarray(sky, np.float32)
  pad = pixels - rd.shape[0]
  rd = np.concatenate([rd, np.tile([[0.0, 0.0, -1.0]], (pad, 1)).astype(np.float32)])
  sky = np.concatenate([sky, np.zeros((pad, 3), np.float32)])
  return tuple(rd[:, k] for k in range(3)) + tuple(sky[:, k] for k in range(3))


# -- vector helpers: tuples of three scalars or [T] arrays -------------------------------------

def _add(u, v):
  return tuple(a + b for a, b in zip(u, v))


def _sub(u, v):
  return tuple(a - b for a, b in zip(u, v))


def _scale(u, s):
  return tuple(a * s for a in u)


def _dot(u, v):
  return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _normalize(v):
  return _scale(v, jax.lax.rsqrt(jnp.maximum(_dot(v, v), 1e-20)))


def _where(c, u, v):
  return tuple(jnp.where(c, a, b) for a, b in zip(u, v))


def _clip01(u):
  return tuple(jnp.clip(a, 0.0, 1.0) for a in u)


def _capsule_hit(origin, rd, a, b, radius, t_min):
  """render._capsule_hits for one capsule: origin, a, b scalar 3-tuples, rd a [T] 3-tuple."""
  ba, oa = _sub(b, a), _sub(origin, a)
  return render_lib.capsule_entry(_dot(ba, ba), _dot(ba, oa), _dot(oa, oa), radius * radius,
                                  _dot(rd, ba), _dot(rd, oa), t_min)


def _nearest(origin, rd, segments, radii, t_min, carried):
  """The nearest hit t [T] over the capsules, its index and, per name in `carried` (a dict of
  per-capsule constants: scalars or 3-tuples), that capsule's value: render._nearest_capsule
  followed by the gathers, with the first capsule winning ties as argmin does."""
  best = jnp.full_like(rd[0], FAR)
  idx = jnp.full(rd[0].shape, -1, jnp.int32)
  chosen = {k: v[0] for k, v in carried.items()}
  for g, ((a, b), r) in enumerate(zip(segments, radii)):
    t = _capsule_hit(origin, rd, a, b, r, t_min)
    better = t < best
    best = jnp.where(better, t, best)
    idx = jnp.where(better, g, idx)
    for k, v in carried.items():
      chosen[k] = (_where(better, v[g], chosen[k]) if isinstance(v[g], tuple)
                   else jnp.where(better, v[g], chosen[k]))
  return best, idx, chosen


def _blinn_phong(n, l, v, diffuse, specular, shininess, light_diffuse, light_specular):
  ndl = _dot(n, l)
  h = _normalize(_add(l, v))
  ndh = jnp.maximum(_dot(n, h), 0.0)
  spec = jnp.where(ndl > 0, jnp.power(ndh, shininess), 0.0)
  diff = jnp.maximum(ndl, 0.0)
  return tuple(diff * ld * d + spec * specular * ls
               for ld, d, ls in zip(light_diffuse, diffuse, light_specular))


class _Frame(NamedTuple):
  """One world's per-frame quantities inside the kernel (render._Frame's): the camera and spot
  light positions, the headlight direction, each capsule's segment and radius, and the
  per-capsule constants that a hit carries (`_nearest`)."""
  ro: tuple
  light_pos: tuple
  head_dir: tuple
  segments: list
  radii: list
  per_capsule: dict
  shadows: bool


def _frame(sc: dict, frame_ref, shadows: bool) -> _Frame:
  """The _Frame of frame_ref: [1 + 2G, 3] flattened, the tracked COM, then each capsule's
  segment end points a, b."""
  vec = lambda i: tuple(frame_ref[3 * i + k] for k in range(3))
  com = vec(0)
  segments = [(vec(1 + 2 * g), vec(2 + 2 * g)) for g in range(len(sc['capsule_radius']))]
  radii = sc['capsule_radius']
  ro = _add(com, sc['cam_offset'])
  light_pos = _add(com, sc['light_offset'])
  head_dir = tuple(row[2] for row in sc['cam_mat'])
  rgb = [tuple(c) for c in sc['capsule_rgb']]
  per_capsule = {'a': [s[0] for s in segments], 'b': [s[1] for s in segments],
                 'radius': radii, 'rgb': rgb, 'specular': sc['capsule_specular'],
                 'shininess': sc['capsule_shininess']}
  return _Frame(ro, light_pos, head_dir, segments, radii, per_capsule, shadows)


def _occluded(f: _Frame, points, own):
  """render._occluded: 1 where a capsule other than `own` lies between the points and the
  spot light."""
  if not f.shadows:
    return jnp.zeros_like(points[0])
  to_point = _sub(points, f.light_pos)
  dist = jnp.sqrt(_dot(to_point, to_point))
  d = _scale(to_point, 1.0 / dist)
  nearest = jnp.full_like(dist, FAR)
  for g, ((a, b), r) in enumerate(zip(f.segments, f.radii)):
    t = _capsule_hit(f.light_pos, d, a, b, r, 1e-4)
    nearest = jnp.minimum(nearest, jnp.where(own == g, FAR, t))
  return (nearest < dist - 1e-4).astype(jnp.float32)


def _capsule_normal(p, a, b, radius):
  ba = _sub(b, a)
  pa = _sub(p, a)
  h = jnp.clip(_dot(pa, ba) / jnp.maximum(_dot(ba, ba), 1e-12), 0.0, 1.0)
  return _scale(_sub(pa, _scale(ba, h)), 1.0 / radius)


def _shade(sc: dict, f: _Frame, p, n, v, diffuse, specular, shininess, shadowed):
  """render._shade: the headlight's and the (possibly shadowed) spot light's colour."""
  ambient = [ha + la for ha, la in zip(sc['head_ambient'], sc['light_ambient'])]
  color = tuple(am * d for am, d in zip(ambient, diffuse))
  color = _add(color, _blinn_phong(n, f.head_dir, v, diffuse, specular, shininess,
                                   sc['head_diffuse'], sc['head_specular']))
  to_light = _normalize(_sub(f.light_pos, p))
  cos_angle = -_dot(to_light, sc['light_dir'])
  cone = jnp.where(cos_angle >= sc['light_cos_cutoff'],
                   jnp.power(jnp.maximum(cos_angle, 0.0), sc['light_exponent']), 0.0)
  spot = _blinn_phong(n, to_light, v, diffuse, specular, shininess,
                      sc['light_diffuse'], sc['light_specular'])
  return _add(color, _scale(spot, cone * (1.0 - shadowed)))


def _floor_hits(sc: dict, ro, rd):
  """render._floor_hits: (t of the floor rectangle, FAR off it; the floor-plane points; which
  rays meet the rectangle)."""
  t_floor = jnp.where(rd[2] < -1e-6, -ro[2] / jnp.minimum(rd[2], -1e-6), FAR)
  pf = _add(ro, _scale(rd, t_floor))
  lo, hi = sc['floor_lo'], sc['floor_hi']
  on_floor = ((t_floor < FAR) & (pf[0] >= lo[0]) & (pf[0] <= hi[0])
              & (pf[1] >= lo[1]) & (pf[1] <= hi[1]))
  return jnp.where(on_floor, t_floor, FAR), pf, on_floor


def _primary(sc: dict, f: _Frame, rd, t_floor, pf):
  """render._primary: (colour of the capsule or floor each ray sees, whether a capsule)."""
  t_cap, idx, cap = _nearest(f.ro, rd, f.segments, f.radii, 1e-4, f.per_capsule)
  hit_cap = t_cap < t_floor
  half = 0.5 * sc['checker_period']
  check = jnp.floor(pf[0] / half) + jnp.floor(pf[1] / half)
  check = check - 2.0 * jnp.floor(check / 2.0)           # jnp's % 2 for floats
  albedo = _where(check == 0, tuple(sc['checker_rgb1']), tuple(sc['checker_rgb2']))
  pc = _add(f.ro, _scale(rd, t_cap))
  p = _where(hit_cap, pc, pf)
  zero, one = jnp.zeros_like(t_cap), jnp.ones_like(t_cap)
  nrm = _where(hit_cap, _capsule_normal(pc, cap['a'], cap['b'], cap['radius']), (zero, zero, one))
  view = _scale(rd, -1.0)
  color = _shade(sc, f, p, nrm, view, _where(hit_cap, cap['rgb'], albedo),
                 jnp.where(hit_cap, cap['specular'], sc['floor_specular']),
                 jnp.where(hit_cap, cap['shininess'], sc['floor_shininess']),
                 _occluded(f, p, jnp.where(hit_cap, idx, -1)))
  return color, hit_cap


def _reflected(sc: dict, f: _Frame, rd, t_floor, hit_cap, color):
  """render._reflected: `color` with the floor's reflection of the walker blended in."""
  flip = lambda u: (u[0], u[1], -u[2])
  mirrored_segments = [(flip(a), flip(b)) for a, b in f.segments]
  t_m, idx_m, cap_m = _nearest(f.ro, rd, mirrored_segments, f.radii, t_floor, f.per_capsule)
  mirror = ~hit_cap & (t_m < FAR)
  pm = flip(_add(f.ro, _scale(rd, t_m)))
  rd_m = flip(rd)
  mirrored = _clip01(_shade(sc, f, pm, _capsule_normal(pm, cap_m['a'], cap_m['b'],
                                                       cap_m['radius']),
                            _scale(rd_m, -1.0), cap_m['rgb'], cap_m['specular'],
                            cap_m['shininess'], _occluded(f, pm, idx_m)))
  refl = sc['floor_reflectance']
  return _where(mirror, _add(_scale(_clip01(color), 1.0 - refl), _scale(mirrored, refl)), color)


def _kernel(sc: dict, shadows: bool, reflection: bool, frame_ref, rdx_ref, rdy_ref, rdz_ref,
            skyr_ref, skyg_ref, skyb_ref, r_ref, g_ref, b_ref):
  """One tile of one frame: render.render's steps on the tile's rays (frame_ref: `_frame`)."""
  rd = (rdx_ref[...], rdy_ref[...], rdz_ref[...])
  f = _frame(sc, frame_ref, shadows)
  t_floor, pf, on_floor = _floor_hits(sc, f.ro, rd)
  color, hit_cap = _primary(sc, f, rd, t_floor, pf)
  if reflection:
    color = _reflected(sc, f, rd, t_floor, hit_cap, color)
  sky = (skyr_ref[...], skyg_ref[...], skyb_ref[...])
  color = _clip01(_where(hit_cap | on_floor, color, sky))
  for ref, c in zip((r_ref, g_ref, b_ref), color):
    ref[...] = (c * 255.0 + 0.5).astype(jnp.uint8)


def check_options(options: render_lib.RenderOptions):
  """Raises ValueError for render options the kernel does not draw (supersampling)."""
  if options.supersample != 1:
    raise ValueError(f"render backend 'pallas' draws one ray per pixel; supersample is "
                     f"{options.supersample} (use the 'xla' backend)")


def render(scene: render_lib.Scene, options: render_lib.RenderOptions, geom_xpos, geom_xmat,
           subtree_com, *, tile: int = TILE, num_warps: int = NUM_WARPS):
  """render.render, as one Pallas kernel: uint8 [size, size, 3] of one world (vmap it for
  many: the pallas_call's batching rule adds the frames to its grid). `tile` pixels per
  program, `num_warps` per program."""
  check_options(options)
  if tile < 32 or tile & (tile - 1):
    raise ValueError(f'tile must be a power of two >= 32 (Triton block), got {tile}')
  size = options.image_size
  pixels = -(-size * size // tile) * tile
  sc = _scene_constants(scene)
  rays_and_sky = [jnp.asarray(c) for c in _pixel_constants(scene, size, pixels)]
  a, b = render_lib.capsule_segments(scene, geom_xpos, geom_xmat)
  com = subtree_com[scene.track_body]
  frame = jnp.concatenate([com[None], jnp.stack([a, b], axis=1).reshape(-1, 3)]).reshape(-1)
  # Padded to a power of two: a Triton block's shape.
  frame = jnp.pad(frame.astype(jnp.float32), (0, _next_pow2(frame.shape[0]) - frame.shape[0]))
  frame_spec = pl.BlockSpec(frame.shape, lambda i: (0,))
  pixel_spec = pl.BlockSpec((tile,), lambda i: (i,))
  out_shape = [jax.ShapeDtypeStruct((pixels,), jnp.uint8)] * 3
  kernel = functools.partial(_kernel, sc, options.shadows, options.reflection)

  def call(interpret):
    extra = {} if interpret else {'compiler_params': _triton_params(num_warps)}
    return pl.pallas_call(kernel, out_shape=out_shape, grid=(pixels // tile,),
                          in_specs=[frame_spec] + [pixel_spec] * 6,
                          out_specs=[pixel_spec] * 3, interpret=interpret,
                          name='walker_render', **extra)(frame, *rays_and_sky)

  channels = jax.lax.platform_dependent(cuda=lambda: call(False), default=lambda: call(True))
  return jnp.stack(channels, axis=-1)[:size * size].reshape(size, size, 3)


def _next_pow2(n: int) -> int:
  return 1 << (n - 1).bit_length()


def _triton_params(num_warps: int):
  from jax.experimental.pallas import triton as pl_triton
  return pl_triton.CompilerParams(num_warps=num_warps, num_stages=1)
