"""Backbones of DreamerV3's feed-forward modules, swappable per module (the paper's Section 4).

- Vector modules (reward, continue, actor, critic) take `mlp | kan | fastkan`:
  [..., D] -> [..., width]. An MLP layer is Linear -> RMSNorm -> SiLU (DreamerV3); a KAN or
  FastKAN layer is the edge-function layer of `kan.py` (no extra norm or activation: the
  learnable edge functions are the nonlinearity).
- Image modules take `cnn | kan | fastkan`. The encoder maps uint8 images [..., 64, 64, 3] to
  features; the KAN kinds flatten the image to 12288 values (uint8/255 - 0.5) first. The decoder
  maps features to images in [0, 1] [..., 64, 64, 3]; the KAN kinds produce a flat 12288 vector
  that is reshaped to the image, then a sigmoid, as the CNN's output.
- The GRU sequence model is never swapped (rssm.py).

The CNNs are the official `dreamerv3/rssm.py` Encoder / Decoder (size12m, strided = False,
outer = False, bspace = blocks) with its init (kernels std 1 / sqrt(fan_in), fan_in = k k in
for a conv and G * I for the block kernel; biases zero; RMSNorm scale one). Deliberate
difference: the decoder's sigmoid runs in float32 (the official code applies it in the compute
dtype before the float32 loss).

`make_backbone(spec, kind, width, depth, options)` is the one factory. BACKBONES is the
table of kinds: each kind maps the roles it can fill ('vector', 'encoder', 'decoder') to a
builder, which takes a `Spec` and the kind's options, its own config table [model.KIND]
passed through as keywords. A new kind is its module class, one line there and, if it has
options, its table in configs/baseline.toml. A wrong combination fails at build time with a
ValueError naming the module and the kinds it allows; `check_config` names the config key.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mjx_kandreamer.config import ConfigError
from mjx_kandreamer.kan import KAN, FastKAN
from mjx_kandreamer.layers import BlockLinear, Linear, RMSNorm, dreamer_init

VECTOR_MODULES = ('reward', 'continue', 'actor', 'critic')
IMAGE_MODULES = ('encoder', 'decoder')


class MLP(nn.Module):
  """`depth` x [Linear -> RMSNorm -> SiLU] of `width` units."""
  width: int
  depth: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    for i in range(self.depth):
      x = Linear(self.width, self.dtype, name=f'linear{i}')(x)
      x = nn.silu(RMSNorm(dtype=self.dtype, name=f'norm{i}')(x))
    return x


class KANStack(nn.Module):
  """`depth` layers of `width` units of `layer` (kan.KAN or kan.FastKAN) with `options`, the
  layer's keyword options (its kind's config table)."""
  width: int
  depth: int
  layer: Any = KAN
  options: Any = None
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    prefix = 'kan' if self.layer is KAN else 'fastkan'
    for i in range(self.depth):
      x = self.layer(self.width, **(self.options or {}), dtype=self.dtype,
                     name=f'{prefix}{i}')(x)
    return x


class Conv(nn.Module):
  """Conv kernel x kernel, stride 1, SAME, DreamerV3's init; float32 parameters ('kernel'
  [k, k, in, out] and 'bias', as flax's nn.Conv names and initialises them).

  The conv is `seed_conv`: under a vmap over seeds (`--seeds`), one plain conv per seed rather
  than JAX's grouped conv. With `upsample` the layer is the decoder's nearest-2x upsample
  followed by the conv, computed in its sub-pixel form (`_subpixel_kernel`): one conv on the
  low-resolution input with a 3x3 kernel (for k = 5) and 4x the output channels, then
  depth-to-space. The same function of the same parameters; per output pixel 9 taps instead
  of 25, on a quarter of the positions, and the upsampled image is never built (0.36x the
  FLOPs, forward and backward).

  With `pool` the layer is the conv followed by the encoder's 2x2 max-pool, computed in
  space-to-depth form (`_space_to_depth_kernel`): the input's 2x2 blocks become 4x the input
  channels, one conv at half resolution (3x3 for k = 5) gives the four phases of each 2x2
  output block as 4x the output channels, and the max over the phases is the pool. The same
  values from the same parameters (each tap of the new kernel is one tap of the old or zero),
  and the same parameter gradients; where outputs of a block tie exactly (a flat image), the
  phases round apart and the input gradient goes to one of them instead of being shared,
  which the encoder never uses (the image takes no gradient). For the image's 3 channels the
  conv reads 12 and writes 4 x features, shapes cuDNN handles better than 3 (1.44x the
  multiply-adds).
  """
  features: int
  kernel: int = 5
  dtype: Any = jnp.float32
  upsample: bool = False
  pool: bool = False

  @nn.compact
  def __call__(self, x):
    k, cin, cout = self.kernel, x.shape[-1], self.features
    w = self.param('kernel', dreamer_init(), (k, k, cin, cout), jnp.float32)
    b = self.param('bias', nn.initializers.zeros, (cout,), jnp.float32)
    if self.upsample and self.pool:
      raise ValueError('nets.Conv: upsample and pool exclude each other')
    if self.upsample:            # taps summed in float32, before the cast
      w = _subpixel_kernel(w)
    if self.pool:                # [N, H, W, C] -> [N, H/2, W/2, (a, b, C)]: pixel (2i + a, 2j + b)
      n, h, wd, _ = x.shape
      x = x.reshape(n, h // 2, 2, wd // 2, 2, cin).transpose(0, 1, 3, 2, 4, 5)
      x = x.reshape(n, h // 2, wd // 2, 4 * cin)
      w = _space_to_depth_kernel(w)
    y = seed_conv(x.astype(self.dtype), w.astype(self.dtype))
    if self.upsample:            # [N, H, W, (p, q, C)] -> [N, 2H, 2W, C]: phase p of row 2i + p
      n, h, wd = y.shape[:3]
      y = y.reshape(n, h, wd, 2, 2, cout).transpose(0, 1, 3, 2, 4, 5).reshape(n, 2 * h, 2 * wd, cout)
    if self.pool:                # the max over the four phases (p, q) of each output block
      y = y.reshape(*y.shape[:3], 4, cout).max(-2)
    return y + b.astype(self.dtype)


def _conv(x, w):
  """SAME conv, stride 1: x [N, H, W, I], w [k, k, I, O] -> [N, H, W, O]."""
  return jax.lax.conv_general_dilated(x, w, (1, 1), 'SAME',
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'))


def _conv_grads(x, w, g):
  """(dL/dx, dL/dw) of `_conv` at (x, w) for the output cotangent g: the conv is linear in
  each argument, so each is its transpose in that argument (no forward conv is computed)."""
  dx, = jax.linear_transpose(lambda x_: _conv(x_, w), x)(g)
  dw, = jax.linear_transpose(lambda w_: _conv(x, w_), w)(g)
  return dx, dw


def _kernel_loop(f):
  """`f(x, w, ...)` whose vmap over a batched kernel `w` (the leading seed axis of `--seeds`)
  calls `f` once per index and stacks the results. JAX's own rule turns a conv whose kernel is
  batched into one grouped conv (feature_group_count = K), for which cuDNN picks among other
  algorithms than for the plain conv, and runs slower (BENCHMARKS.md); per seed it stays the
  plain conv of a single run. Where `w` is not batched, JAX's rule applies (the mapped axis
  joins the conv's batch)."""
  g = jax.custom_batching.custom_vmap(f)

  @g.def_vmap
  def rule(axis_size, in_batched, *args):
    if not in_batched[1]:
      out = jax.vmap(f, in_axes=[0 if b else None for b in in_batched])(*args)
    else:
      outs = [g(*(a[i] if b else a for a, b in zip(args, in_batched)))
              for i in range(axis_size)]
      out = jax.tree_util.tree_map(lambda *o: jnp.stack(o), *outs)
    return out, jax.tree_util.tree_map(lambda _: True, out)

  return g


_looped_conv = _kernel_loop(_conv)
_looped_conv_grads = _kernel_loop(_conv_grads)


@jax.custom_vjp
def seed_conv(x, w):
  """`_conv`, whose forward and backward convs each run once per seed under a vmap over
  seeds (`_kernel_loop`) rather than as one grouped conv; without a vmap, `_conv` itself."""
  return _looped_conv(x, w)


def _seed_conv_fwd(x, w):
  return _looped_conv(x, w), (x, w)


def _seed_conv_bwd(res, g):
  return _looped_conv_grads(*res, g)


seed_conv.defvjp(_seed_conv_fwd, _seed_conv_bwd)


def subpixel_taps(kernel: int) -> np.ndarray:
  """m [2, t, kernel] of 0/1: m[p, a, d] = 1 where tap d of a SAME conv `kernel` wide over a
  nearest-2x upsampled axis, at output row 2i + p, reads source row i + a - t // 2. Tap d
  reads upsampled row 2i + p + d - kernel // 2, whose source row is the block that
  space_to_depth_taps gives for it, so m is that table summed over the row's phase; for an odd
  kernel the offsets are symmetric (t = 3 for 5, 5 for 7), so the result is a SAME conv of the
  source."""
  return space_to_depth_taps(kernel).sum(2)


def _subpixel_kernel(w):
  """The [k, k, I, O] kernel of conv(upsample2(x)) as the [t, t, I, 4 O] kernel of a SAME conv
  of x whose output channel (p, q, o) is output phase (p, q): the taps of each phase that read
  the same source pixel summed (t = 3 for k = 5; zero padding of x matches that of the
  upsampled image, so borders agree exactly)."""
  m = jnp.asarray(subpixel_taps(w.shape[0]))
  sub = jnp.einsum('pad,qbe,deio->abipqo', m, m, w)
  return sub.reshape(*sub.shape[:3], -1)


def space_to_depth_taps(kernel: int) -> np.ndarray:
  """m [2, t, 2, kernel] of 0/1: m[p, u, a, d] = 1 where tap d of a SAME conv `kernel` wide, at
  output row 2i + p, reads input row 2(i + u - t // 2) + a (row phase a of the block u - t // 2
  blocks away). Tap d reads row 2i + p + d - kernel // 2; t = 3 for kernel 3 and 5, 5 for 7. The
  half-resolution conv's SAME padding of t // 2 blocks covers the full-resolution padding."""
  if kernel % 2 == 0:
    raise ValueError(f'2x2-phase conv (sub-pixel, space-to-depth): the kernel size must be odd, '
                     f'got {kernel}')
  half = kernel // 2
  reach = -(-half // 2)                                # ceil(half / 2) blocks on each side
  m = np.zeros((2, 2 * reach + 1, 2, kernel), np.float32)
  for p in (0, 1):
    for d in range(kernel):
      u, a = divmod(p + d - half, 2)
      m[p, u + reach, a, d] = 1.0
  return m


def _space_to_depth_kernel(w):
  """The [k, k, I, O] kernel of a SAME conv as the [t, t, 4 I, 4 O] kernel of a SAME conv of
  the space-to-depth input, whose channel (a, b, c) at block (i, j) is channel c of input
  pixel (2i + a, 2j + b); output channel (p, q, o) at block (i, j) is channel o of output
  pixel (2i + p, 2j + q). Each entry is one entry of w or zero."""
  m = jnp.asarray(space_to_depth_taps(w.shape[0]))
  s2d = jnp.einsum('puad,qvbe,deio->uvabipqo', m, m, w)
  t = s2d.shape[0]
  return s2d.reshape(t, t, 4 * w.shape[2], 4 * w.shape[3])


def max_pool2(x):
  """2x2 max-pool, stride 2, as the official encoder writes it (a reshape and a max): its
  gradient is a mask (tied maxima share it), not the scatter of reduce_window's gradient."""
  n, h, w, c = x.shape
  return x.reshape(n, h // 2, 2, w // 2, 2, c).max((2, 4))


def _image_in(image):
  return image.astype(jnp.float32) / 255.0 - 0.5


class ConvEncoder(nn.Module):
  """DreamerV3's CNN: stages of Conv 5x5 (stride 1, SAME) -> 2x2 max-pool -> RMSNorm -> SiLU."""
  depth: int = 16
  mults: Sequence[int] = (2, 3, 4, 4)
  kernel: int = 5
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, image):
    x = _image_in(image).astype(self.dtype)
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:])
    for i, m in enumerate(self.mults):
      # The image's stage pools inside its conv, in space-to-depth form (Conv's `pool`): its 3
      # channels suit cuDNN poorly; the other stages already have tens of channels.
      first = i == 0
      x = Conv(self.depth * m, self.kernel, self.dtype, pool=first, name=f'conv{i}')(x)
      if not first:
        x = max_pool2(x)
      x = nn.silu(RMSNorm(dtype=self.dtype, name=f'norm{i}')(x))
    return x.reshape(*lead, -1)


class ConvDecoder(nn.Module):
  """DreamerV3's CNN decoder of feat = concat(deter, flat stoch).

  The (4, 4, C) seed image is the sum of a block-linear map of deter (`blocks` groups, each
  filling C / blocks channels) and Linear(stoch_units) -> RMSNorm -> SiLU -> Linear of the
  stoch part; then RMSNorm -> SiLU, stages of nearest-2x upsample + Conv 5x5 + RMSNorm + SiLU,
  a last upsample and Conv 5x5 to 3 channels, sigmoid. With `subpixel` (the default) each
  upsample + conv runs as one sub-pixel conv (Conv's `upsample`): the same function.
  """
  deter: int
  image_shape: Sequence[int] = (64, 64, 3)
  depth: int = 16
  mults: Sequence[int] = (2, 3, 4, 4)
  kernel: int = 5
  stoch_units: int = 512
  blocks: int = 8
  subpixel: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feat):
    lead = feat.shape[:-1]
    feat = feat.reshape(-1, feat.shape[-1])
    deter, stoch = feat[:, :self.deter], feat[:, self.deter:]
    stages = len(self.mults)
    side = self.image_shape[0] // 2 ** stages
    chans = [self.depth * m for m in reversed(self.mults)]
    g = self.blocks
    if not decoder_blocks_fit(self.deter, self.depth, self.mults, g):
      raise ValueError(f'decoder: deter ({self.deter}) and channels ({chans[0]}) must be '
                       f'divisible by blocks ({g})')
    x0 = BlockLinear(side * side * chans[0] // g, self.dtype, name='deter_proj')(
        deter.reshape(-1, g, self.deter // g))
    # (g h w c) -> h w (g c): each group owns C / g channels of every pixel.
    x0 = x0.reshape(-1, g, side, side, chans[0] // g).transpose(0, 2, 3, 1, 4)
    x0 = x0.reshape(-1, side, side, chans[0])
    x1 = Linear(self.stoch_units, self.dtype, name='stoch_hidden')(stoch)
    x1 = nn.silu(RMSNorm(dtype=self.dtype, name='stoch_norm')(x1))
    x1 = Linear(side * side * chans[0], self.dtype, name='stoch_proj')(x1)
    x = x0 + x1.reshape(-1, side, side, chans[0])
    x = nn.silu(RMSNorm(dtype=self.dtype, name='norm_in')(x))
    for i, c in enumerate(chans[1:]):
      x = self._upsample_conv(x, c, f'conv{i}')
      x = nn.silu(RMSNorm(dtype=self.dtype, name=f'norm{i}')(x))
    x = self._upsample_conv(x, self.image_shape[-1], 'out')
    return jax.nn.sigmoid(x.astype(jnp.float32)).reshape(*lead, *self.image_shape)

  def _upsample_conv(self, x, features, name):
    """Nearest-2x upsample, then Conv 5x5: in one sub-pixel conv (Conv's `upsample`) unless
    `subpixel` is off."""
    if self.subpixel:
      return Conv(features, self.kernel, self.dtype, upsample=True, name=name)(x)
    x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    return Conv(features, self.kernel, self.dtype, name=name)(x)


class KANEncoder(nn.Module):
  """Flattened image (12288 values) -> `stack` (a KANStack)."""
  stack: nn.Module

  @nn.compact
  def __call__(self, image):
    x = _image_in(image)
    return self.stack(x.reshape(*x.shape[:-3], -1))


class KANDecoder(nn.Module):
  """Features -> `stack` (a KANStack) -> Linear to 12288 -> image, sigmoid.

  The flat output is a Linear map of the KAN features: with a KAN layer there the paper's
  KAN-Vis / FKAN-Vis totals are exceeded by ~1.2M (derivation in configs/kan_vis.toml).
  """
  stack: nn.Module
  image_shape: Sequence[int] = (64, 64, 3)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feat):
    x = Linear(int(np.prod(self.image_shape)), self.dtype, name='out')(self.stack(feat))
    x = jax.nn.sigmoid(x.astype(jnp.float32))
    return x.reshape(*feat.shape[:-1], *self.image_shape)


class Spec(NamedTuple):
  """What every builder gets: the module ('reward', ..., 'decoder') and its size (width and
  depth; None for a kind that its options size), and the agent's context: the compute dtype,
  the image shape, the RSSM's deter size (the CNN decoder splits its input there), whether
  the CNN decoder computes upsample + conv as one sub-pixel conv ([impl])."""
  module: str
  width: int | None = None
  depth: int | None = None
  dtype: Any = jnp.float32
  image_shape: tuple = (64, 64, 3)
  deter: int | None = None
  decoder_subpixel: bool = True


def _mlp(s: Spec):
  return MLP(s.width, s.depth, dtype=s.dtype, name=s.module)


def _kan_stack(layer, s: Spec, **options):
  return KANStack(s.width, s.depth, layer, options, s.dtype, name=s.module)


def _kan_encoder(layer, s: Spec, **options):
  return KANEncoder(KANStack(s.width, s.depth, layer, options, s.dtype), name=s.module)


def _kan_decoder(layer, s: Spec, **options):
  return KANDecoder(KANStack(s.width, s.depth, layer, options, s.dtype), tuple(s.image_shape),
                    s.dtype, name=s.module)


def _conv_encoder(s: Spec, depth: int = 16, mults=(2, 3, 4, 4), kernel: int = 5, **_):
  """[model.cnn]'s decoder keys do not concern the encoder."""
  return ConvEncoder(depth, tuple(mults), kernel, dtype=s.dtype, name=s.module)


def _conv_decoder(s: Spec, depth: int = 16, mults=(2, 3, 4, 4), kernel: int = 5,
                  decoder_stoch_units: int = 512, decoder_blocks: int = 8):
  if s.deter is None:
    raise ValueError('decoder: the cnn kind needs deter (the deter size of its input)')
  return ConvDecoder(s.deter, tuple(s.image_shape), depth, tuple(mults), kernel,
                     decoder_stoch_units, decoder_blocks, s.decoder_subpixel, dtype=s.dtype,
                     name=s.module)


def _layers(layer):
  return {'vector': functools.partial(_kan_stack, layer),
          'encoder': functools.partial(_kan_encoder, layer),
          'decoder': functools.partial(_kan_decoder, layer)}


# kind -> {role: builder}; the role of a vector module is 'vector', of an image module its name.
# A builder takes a Spec and the kind's options (its [model.KIND] table) as keywords.
BACKBONES = {
    'mlp': {'vector': _mlp},
    'cnn': {'encoder': _conv_encoder, 'decoder': _conv_decoder},
    'kan': _layers(KAN),
    'fastkan': _layers(FastKAN),
}
UNSIZED = ('cnn',)          # kinds that their options size: width and depth are 0


def allowed_kinds(module: str) -> tuple[str, ...]:
  """The kinds that can fill `module` ('reward', ..., 'decoder'), in BACKBONES' order."""
  role = _role(module)
  return tuple(k for k, roles in BACKBONES.items() if role in roles)


def _role(module: str) -> str:
  if module == 'sequence':
    raise ValueError('sequence: the GRU sequence model is never swapped (rssm.py builds it)')
  if module in VECTOR_MODULES:
    return 'vector'
  if module in IMAGE_MODULES:
    return module
  raise ValueError(f'unknown module {module!r}; known: {", ".join(VECTOR_MODULES + IMAGE_MODULES)}')


def _size_error(module: str, kind: str, width, depth) -> str | None:
  """Why `width` / `depth` do not fit `kind` (None where they do)."""
  if kind in UNSIZED:
    if width or depth:
      return f'{module}: width and depth must be 0 for kind {kind} ([model.{kind}] sizes it)'
    return None
  for name, v in (('width', width), ('depth', depth)):
    if v is None or isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
      return f'{module}: {name} must be a positive integer for kind {kind}, got {v!r}'
  return None


def make_backbone(spec: Spec | str, kind: str, width: int | None = None,
                  depth: int | None = None, options: Mapping | None = None) -> nn.Module:
  """The backbone of module `spec.module` ('reward', ..., 'decoder'; a bare name for a Spec
  with the defaults) of kind `kind`, sized `width` x `depth`, with the kind's `options` dict
  passed to its builder as keywords (the builder's defaults where left out: kan.py's KAN 8,
  3, [-5, 5], 'fixed' and FastKAN 8, [-2, 2], True; the CNN's size12m). ValueError naming the
  module for a kind it cannot take or a size that does not fit."""
  spec = Spec(spec) if isinstance(spec, str) else spec
  allowed = allowed_kinds(spec.module)
  if kind not in allowed:
    raise ValueError(f'{spec.module}: backbone kind {kind!r} is not allowed for this module; '
                     f'allowed: {", ".join(allowed)}')
  error = _size_error(spec.module, kind, width, depth)
  if error:
    raise ValueError(error)
  spec = spec._replace(width=width or None, depth=depth or None)
  return BACKBONES[kind][_role(spec.module)](spec, **(options or {}))


def decoder_blocks_fit(deter: int, depth: int, mults: Sequence[int], blocks: int) -> bool:
  """Whether the CNN decoder's block-linear map of deter fits: `blocks` divides deter and the
  channels of its first stage, depth x mults[-1]."""
  return deter % blocks == 0 and depth * mults[-1] % blocks == 0


def check_config(cfg):
  """ConfigError naming the key where a module's kind, width or depth does not fit the
  backbone table, or model.cnn.decoder_blocks the decoder's block map (decoder_blocks_fit);
  the driver calls it once, right after loading the config."""
  for name in VECTOR_MODULES + IMAGE_MODULES:
    mod = cfg.model[name]
    allowed = allowed_kinds(name)
    if mod.kind not in allowed:
      raise ConfigError(f'model.{name}.kind: {mod.kind!r} is not allowed for {name}; '
                        f'allowed: {", ".join(allowed)}')
    error = _size_error(name, mod.kind, mod.width, mod.depth)
    if error:
      raise ConfigError(f'model.{error}')
  m, c = cfg.model, cfg.model.cnn
  if not decoder_blocks_fit(m.deter, c.depth, c.mults, c.decoder_blocks):
    raise ConfigError(f'model.cnn.decoder_blocks ({c.decoder_blocks}) must divide model.deter '
                      f'({m.deter}) and the decoder\'s first channels, model.cnn.depth x '
                      f'mults[-1] ({c.depth * c.mults[-1]})')


def options(cfg, kind: str) -> dict:
  """The options of backbone `kind`: its [model.KIND] table, none where it has no table."""
  table = cfg.model.get(kind)
  return dict(table) if isinstance(table, Mapping) else {}
