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

`make_backbone(module, kind, ...)` is the one factory; a wrong combination fails at build time
with a ValueError naming the module and the kinds it allows.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mjx_kandreamer.kan import KAN, FastKAN, RMSNorm, dreamer_init

VECTOR_MODULES = ('reward', 'continue', 'actor', 'critic')
IMAGE_MODULES = ('encoder', 'decoder')
VECTOR_KINDS = ('mlp', 'kan', 'fastkan')
IMAGE_KINDS = ('cnn', 'kan', 'fastkan')


class Linear(nn.Module):
  """Dense layer with DreamerV3's init; float32 parameters, compute in `dtype`."""
  features: int
  dtype: Any = jnp.float32
  kernel_init: Any = None

  @nn.compact
  def __call__(self, x):
    return nn.Dense(self.features, dtype=self.dtype, param_dtype=jnp.float32,
                    kernel_init=self.kernel_init or dreamer_init(),
                    bias_init=nn.initializers.zeros, name='dense')(x.astype(self.dtype))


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
  """`depth` KAN or FastKAN layers of `width` units."""
  width: int
  depth: int
  kind: str = 'kan'
  grid_size: int | None = None      # None: the layer's default (the paper's values, kan.py)
  order: int | None = None          # KAN only
  grid_range: Sequence[float] | None = None
  spline_scale: str | None = None   # KAN only: 'fixed' | 'per_edge'
  input_norm: bool | None = None    # FastKAN only
  contraction: str | None = None    # 'einsum' | 'per_basis' (kan.py)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    kw = {k: v for k, v in (('grid_size', self.grid_size), ('grid_range', self.grid_range),
                            ('contraction', self.contraction)) if v is not None}
    if 'grid_range' in kw:
      kw['grid_range'] = tuple(kw['grid_range'])
    if self.kind == 'kan':
      kw.update({k: v for k, v in (('order', self.order), ('spline_scale', self.spline_scale))
                 if v is not None})
    elif self.input_norm is not None:
      kw['input_norm'] = self.input_norm
    layer = KAN if self.kind == 'kan' else FastKAN
    for i in range(self.depth):
      x = layer(self.width, **kw, dtype=self.dtype, name=f'{self.kind}{i}')(x)
    return x


class Conv(nn.Module):
  """Conv kernel x kernel, stride 1, SAME, DreamerV3's init; float32 parameters ('kernel'
  [k, k, in, out] and 'bias', as flax's nn.Conv names and initialises them).

  With `channel_multiple` m > 1, input and output channels are zero-padded to multiples of m for
  the convolution and the output is sliced back: the same values and gradients (the padded
  weights are constant zeros, not parameters), but GPU convolution libraries pick tensor-core
  kernels for channel counts like 8 where 3 (the RGB image in, the image out) gets generic ones.

  With `upsample` the layer is the decoder's nearest-2x upsample followed by the conv,
  computed in its sub-pixel form (`_subpixel_kernel`): one conv on the low-resolution input
  with a 3x3 kernel (for k = 5) and 4x the output channels, then depth-to-space. The same
  function of the same parameters; per output pixel 9 taps instead of 25, on a quarter of the
  positions, and the upsampled image is never built (0.36x the FLOPs, forward and backward).
  """
  features: int
  kernel: int = 5
  dtype: Any = jnp.float32
  channel_multiple: int = 1
  upsample: bool = False

  @nn.compact
  def __call__(self, x):
    k, cin, cout = self.kernel, x.shape[-1], self.features
    w = self.param('kernel', dreamer_init((0, 1, 2)), (k, k, cin, cout), jnp.float32)
    b = self.param('bias', nn.initializers.zeros, (cout,), jnp.float32)
    if self.upsample:            # taps summed in float32, before the cast
      w = _subpixel_kernel(w)
    x, w = x.astype(self.dtype), w.astype(self.dtype)
    conv_out = w.shape[-1]
    m = self.channel_multiple
    pad_in, pad_out = -cin % m, -conv_out % m
    if pad_in:
      x = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, pad_in)])
    if pad_in or pad_out:
      w = jnp.pad(w, ((0, 0), (0, 0), (0, pad_in), (0, pad_out)))
    y = jax.lax.conv_general_dilated(x, w, (1, 1), 'SAME',
                                     dimension_numbers=('NHWC', 'HWIO', 'NHWC'))[..., :conv_out]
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
  channel_multiple: int = 1
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, image):
    x = _image_in(image).astype(self.dtype)
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:])
    for i, m in enumerate(self.mults):
      x = Conv(self.depth * m, self.kernel, self.dtype, self.channel_multiple, name=f'conv{i}')(x)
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
  channel_multiple: int = 1
  subpixel: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feat):
    from mjx_kandreamer.rssm import BlockLinear      # rssm imports this module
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
      return Conv(features, self.kernel, self.dtype, self.channel_multiple, upsample=True,
                  name=name)(x)
    x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    return Conv(features, self.kernel, self.dtype, self.channel_multiple, name=name)(x)


class KANEncoder(nn.Module):
  """Flattened image (12288 values) -> KAN / FastKAN stack."""
  width: int
  depth: int
  kind: str = 'kan'
  layer_kwargs: Any = None
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, image):
    x = _image_in(image)
    x = x.reshape(*x.shape[:-3], -1)
    return KANStack(self.width, self.depth, self.kind, dtype=self.dtype,
                    **(self.layer_kwargs or {}), name='stack')(x)


class KANDecoder(nn.Module):
  """Features -> `depth` KAN / FastKAN layers -> Linear to 12288 -> image, sigmoid.

  The flat output is a Linear map of the KAN features: with a KAN layer there the paper's
  KAN-Vis / FKAN-Vis totals are exceeded by ~1.2M (derivation in configs/kan_vis.toml).
  """
  width: int
  depth: int
  kind: str = 'kan'
  image_shape: Sequence[int] = (64, 64, 3)
  layer_kwargs: Any = None
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feat):
    x = KANStack(self.width, self.depth, self.kind, dtype=self.dtype,
                 **(self.layer_kwargs or {}), name='stack')(feat)
    x = Linear(int(np.prod(self.image_shape)), self.dtype, name='out')(x)
    x = jax.nn.sigmoid(x.astype(jnp.float32))
    return x.reshape(*feat.shape[:-1], *self.image_shape)


def _check(module, kind, width, depth, allowed):
  if kind not in allowed:
    raise ValueError(f'{module}: backbone kind {kind!r} is not allowed for this module; '
                     f'allowed: {", ".join(allowed)}')
  for name, v in (('width', width), ('depth', depth)):
    if v is not None and (not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1):
      raise ValueError(f'{module}: {name} must be a positive integer, got {v!r}')


def make_backbone(module: str, kind: str, width: int | None = None, depth: int | None = None,
                  *, cnn_depth: int = 16, cnn_mults: Sequence[int] = (2, 3, 4, 4),
                  cnn_kernel: int = 5, cnn_channel_multiple: int = 1,
                  cnn_decoder_subpixel: bool = True,
                  image_shape: Sequence[int] = (64, 64, 3),
                  deter: int | None = None, decoder_stoch_units: int = 512,
                  decoder_blocks: int = 8, grid_size: int | None = None,
                  order: int | None = None, grid_range: Sequence[float] | None = None,
                  spline_scale: str | None = None, input_norm: bool | None = None,
                  contraction: str | None = None, dtype: Any = jnp.float32) -> nn.Module:
  """The backbone of DreamerV3 module `module` ('reward', ..., 'decoder') of kind `kind`.

  `width` / `depth` size MLP and KAN stacks; `cnn_*` size the CNNs; the CNN decoder also needs
  `deter` (the size of the deter part of its input) and its stoch projection width.
  `grid_size`, `order`, `grid_range`, `spline_scale`, `input_norm` and `contraction` override
  the KAN / FastKAN defaults (kan.py: 8, 3, [-5, 5], 'fixed' / 8, [-2, 2], True; 'einsum').
  """
  if module == 'sequence':
    raise ValueError('sequence: the GRU sequence model is never swapped (rssm.py builds it)')
  if module in VECTOR_MODULES:
    allowed = VECTOR_KINDS
  elif module in IMAGE_MODULES:
    allowed = IMAGE_KINDS
  else:
    raise ValueError(f'unknown module {module!r}; known: {", ".join(VECTOR_MODULES + IMAGE_MODULES)}')
  needs_size = kind != 'cnn'
  _check(module, kind, width if needs_size else None, depth if needs_size else None, allowed)
  if needs_size and (width is None or depth is None):
    raise ValueError(f'{module}: kind {kind!r} needs width and depth')
  kw = {}
  if kind in ('kan', 'fastkan'):
    if grid_size is not None:
      kw['grid_size'] = grid_size
    if grid_range is not None:
      kw['grid_range'] = tuple(grid_range)
    if contraction is not None:
      kw['contraction'] = contraction
    if kind == 'kan':
      kw.update({k: v for k, v in (('order', order), ('spline_scale', spline_scale))
                 if v is not None})
    elif input_norm is not None:
      kw['input_norm'] = input_norm
  if kind == 'mlp':
    return MLP(width, depth, dtype=dtype, name=module)
  if module in VECTOR_MODULES:
    return KANStack(width, depth, kind, dtype=dtype, **kw, name=module)
  if module == 'encoder':
    if kind == 'cnn':
      return ConvEncoder(cnn_depth, tuple(cnn_mults), cnn_kernel, cnn_channel_multiple,
                         dtype=dtype, name=module)
    return KANEncoder(width, depth, kind, kw, dtype=dtype, name=module)
  if kind == 'cnn':
    if deter is None:
      raise ValueError('decoder: the cnn kind needs deter (the deter size of its input)')
    return ConvDecoder(deter, tuple(image_shape), cnn_depth, tuple(cnn_mults), cnn_kernel,
                       decoder_stoch_units, decoder_blocks, cnn_channel_multiple,
                       cnn_decoder_subpixel, dtype=dtype, name=module)
  return KANDecoder(width, depth, kind, tuple(image_shape), kw, dtype=dtype, name=module)
