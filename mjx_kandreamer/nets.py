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

`make_backbone(module, kind, ...)` is the one factory. BACKBONES is the table of kinds: each
kind maps the roles it can fill ('vector', 'encoder', 'decoder') to a builder, so a new kind
is its module class and one line there. A wrong combination fails at build time with a
ValueError naming the module and the kinds it allows.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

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
  """`depth` KAN or FastKAN layers of `width` units; `layer_kwargs` are the layer's options
  (grid_size, grid_range, and order / spline_scale for KAN or input_norm for FastKAN)."""
  width: int
  depth: int
  kind: str = 'kan'
  layer_kwargs: Any = None
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    layer = KAN if self.kind == 'kan' else FastKAN
    for i in range(self.depth):
      x = layer(self.width, **(self.layer_kwargs or {}), dtype=self.dtype,
                name=f'{self.kind}{i}')(x)
    return x


class Conv(nn.Module):
  """Conv kernel x kernel, stride 1, SAME, DreamerV3's init; float32 parameters ('kernel'
  [k, k, in, out] and 'bias', as flax's nn.Conv names and initialises them).

  With `upsample` the layer is the decoder's nearest-2x upsample followed by the conv,
  computed in its sub-pixel form (`_subpixel_kernel`): one conv on the low-resolution input
  with a 3x3 kernel (for k = 5) and 4x the output channels, then depth-to-space. The same
  function of the same parameters; per output pixel 9 taps instead of 25, on a quarter of the
  positions, and the upsampled image is never built (0.36x the FLOPs, forward and backward).
  """
  features: int
  kernel: int = 5
  dtype: Any = jnp.float32
  upsample: bool = False

  @nn.compact
  def __call__(self, x):
    k, cin, cout = self.kernel, x.shape[-1], self.features
    w = self.param('kernel', dreamer_init(), (k, k, cin, cout), jnp.float32)
    b = self.param('bias', nn.initializers.zeros, (cout,), jnp.float32)
    if self.upsample:            # taps summed in float32, before the cast
      w = _subpixel_kernel(w)
    y = jax.lax.conv_general_dilated(x.astype(self.dtype), w.astype(self.dtype), (1, 1), 'SAME',
                                     dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
    if self.upsample:            # [N, H, W, (p, q, C)] -> [N, 2H, 2W, C]: phase p of row 2i + p
      n, h, wd = y.shape[:3]
      y = y.reshape(n, h, wd, 2, 2, cout).transpose(0, 1, 3, 2, 4, 5).reshape(n, 2 * h, 2 * wd, cout)
    return y + b.astype(self.dtype)


def _subpixel_taps(kernel: int) -> np.ndarray:
  """m [2, t, kernel] of 0/1: m[p, a, d] = 1 where tap d of a SAME conv `kernel` wide over a
  nearest-2x upsampled axis, at output row 2i + p, reads source row i + a - t // 2. Tap d
  reads upsampled row 2i + p + d - kernel // 2, that is source row i + (p + d - kernel // 2) // 2;
  for an odd kernel the offsets are symmetric (t = 3 for 5, 5 for 7), so the result is a SAME
  conv of the source."""
  if kernel % 2 == 0:
    raise ValueError(f'sub-pixel conv: the kernel size must be odd, got {kernel}')
  half = kernel // 2
  offsets = [[(p + d - half) // 2 for d in range(kernel)] for p in (0, 1)]
  taps = 2 * max(max(o) for o in offsets) + 1
  m = np.zeros((2, taps, kernel), np.float32)
  for p in (0, 1):
    for d, o in enumerate(offsets[p]):
      m[p, o + taps // 2, d] = 1.0
  return m


def _subpixel_kernel(w):
  """The [k, k, I, O] kernel of conv(upsample2(x)) as the [t, t, I, 4 O] kernel of a SAME conv
  of x whose output channel (p, q, o) is output phase (p, q): the taps of each phase that read
  the same source pixel summed (t = 3 for k = 5; zero padding of x matches that of the
  upsampled image, so borders agree exactly)."""
  m = jnp.asarray(_subpixel_taps(w.shape[0]))
  sub = jnp.einsum('pad,qbe,deio->abipqo', m, m, w)
  return sub.reshape(*sub.shape[:3], -1)


def _max_pool2(x):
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
      x = Conv(self.depth * m, self.kernel, self.dtype, name=f'conv{i}')(x)
      x = _max_pool2(x)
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
    if self.deter % g or chans[0] % g:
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


def _kan_options(kind, grid_size, order, grid_range, spline_scale, input_norm) -> dict:
  """The KAN / FastKAN layer options that are set (None keeps the layer's default)."""
  names = ('grid_size', 'grid_range') + (('order', 'spline_scale') if kind == 'kan' else ('input_norm',))
  given = dict(grid_size=grid_size, order=order, grid_range=grid_range,
               spline_scale=spline_scale, input_norm=input_norm)
  kw = {k: given[k] for k in names if given[k] is not None}
  if 'grid_range' in kw:
    kw['grid_range'] = tuple(kw['grid_range'])
  return kw


def _mlp(a):
  return MLP(a['width'], a['depth'], dtype=a['dtype'], name=a['module'])


def _kan_stack(a):
  return KANStack(a['width'], a['depth'], a['kind'], a['layer'], a['dtype'], name=a['module'])


def _conv_encoder(a):
  return ConvEncoder(a['cnn_depth'], tuple(a['cnn_mults']), a['cnn_kernel'], dtype=a['dtype'],
                     name=a['module'])


def _conv_decoder(a):
  if a['deter'] is None:
    raise ValueError('decoder: the cnn kind needs deter (the deter size of its input)')
  return ConvDecoder(a['deter'], tuple(a['image_shape']), a['cnn_depth'], tuple(a['cnn_mults']),
                     a['cnn_kernel'], a['decoder_stoch_units'], a['decoder_blocks'],
                     a['cnn_decoder_subpixel'], dtype=a['dtype'], name=a['module'])


def _kan_encoder(a):
  return KANEncoder(KANStack(a['width'], a['depth'], a['kind'], a['layer'], a['dtype']),
                    name=a['module'])


def _kan_decoder(a):
  return KANDecoder(KANStack(a['width'], a['depth'], a['kind'], a['layer'], a['dtype']),
                    tuple(a['image_shape']), a['dtype'], name=a['module'])


# kind -> {role: builder}; the role of a vector module is 'vector', of an image module its name.
# A builder takes make_backbone's arguments as a dict.
BACKBONES = {
    'mlp': {'vector': _mlp},
    'cnn': {'encoder': _conv_encoder, 'decoder': _conv_decoder},
    'kan': {'vector': _kan_stack, 'encoder': _kan_encoder, 'decoder': _kan_decoder},
    'fastkan': {'vector': _kan_stack, 'encoder': _kan_encoder, 'decoder': _kan_decoder},
}
UNSIZED = ('cnn',)          # kinds that [model.cnn] sizes: width and depth are 0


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


def _check_size(module: str, name: str, v):
  if v is None or isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
    raise ValueError(f'{module}: {name} must be a positive integer, got {v!r}')


def make_backbone(module: str, kind: str, width: int | None = None, depth: int | None = None,
                  *, cnn_depth: int = 16, cnn_mults: Sequence[int] = (2, 3, 4, 4),
                  cnn_kernel: int = 5, cnn_decoder_subpixel: bool = True,
                  image_shape: Sequence[int] = (64, 64, 3),
                  deter: int | None = None, decoder_stoch_units: int = 512,
                  decoder_blocks: int = 8, grid_size: int | None = None,
                  order: int | None = None, grid_range: Sequence[float] | None = None,
                  spline_scale: str | None = None, input_norm: bool | None = None,
                  dtype: Any = jnp.float32) -> nn.Module:
  """The backbone of DreamerV3 module `module` ('reward', ..., 'decoder') of kind `kind`.

  `width` / `depth` size MLP and KAN stacks; `cnn_*` size the CNNs; the CNN decoder also needs
  `deter` (the size of the deter part of its input) and its stoch projection width.
  `grid_size`, `order`, `grid_range`, `spline_scale` and `input_norm` override the KAN /
  FastKAN defaults (kan.py: 8, 3, [-5, 5], 'fixed' / 8, [-2, 2], True).
  """
  allowed = allowed_kinds(module)
  if kind not in allowed:
    raise ValueError(f'{module}: backbone kind {kind!r} is not allowed for this module; '
                     f'allowed: {", ".join(allowed)}')
  if kind not in UNSIZED:
    _check_size(module, 'width', width)
    _check_size(module, 'depth', depth)
  args = dict(module=module, kind=kind, width=width, depth=depth, cnn_depth=cnn_depth,
              cnn_mults=cnn_mults, cnn_kernel=cnn_kernel,
              cnn_decoder_subpixel=cnn_decoder_subpixel, image_shape=image_shape, deter=deter,
              decoder_stoch_units=decoder_stoch_units, decoder_blocks=decoder_blocks,
              dtype=dtype,
              layer=_kan_options(kind, grid_size, order, grid_range, spline_scale, input_norm))
  return BACKBONES[kind][_role(module)](args)
