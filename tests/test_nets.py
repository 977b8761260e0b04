"""The backbone factory: every allowed kind builds, runs and counts as expected; bad ones fail."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import kan, layers, nets


def count(params):
  return sum(int(np.prod(p.shape)) for p in jax.tree_util.tree_leaves(params))


@pytest.mark.parametrize('module', nets.VECTOR_MODULES)
@pytest.mark.parametrize('kind', nets.allowed_kinds('reward'))
def test_vector_backbones(module, kind):
  net = nets.make_backbone(module, kind, width=12, depth=2)
  x = jnp.ones((2, 5, 40))
  params = net.init(jax.random.PRNGKey(0), x)
  y = net.apply(params, x)
  assert y.shape == (2, 5, 12)
  expected = {
      'mlp': (40 * 12 + 12 + 12) + (12 * 12 + 12 + 12),
      'kan': kan.kan_param_count(40, 12) + kan.kan_param_count(12, 12),
      'fastkan': kan.fastkan_param_count(40, 12) + kan.fastkan_param_count(12, 12),
  }[kind]
  assert count(params) == expected


def test_cnn_encoder_and_decoder_shapes_and_counts():
  enc = nets.make_backbone('encoder', 'cnn', options=dict(depth=4))
  img = jnp.zeros((3, 64, 64, 3), jnp.uint8)
  p = enc.init(jax.random.PRNGKey(0), img)
  feat = enc.apply(p, img)
  assert feat.shape == (3, 4 * 4 * 16)
  c = [8, 12, 16, 16]
  convs = 25 * 3 * c[0] + c[0] + sum(25 * a * b + b for a, b in zip(c[:-1], c[1:]))
  assert count(p) == convs + sum(c)     # + RMSNorm scales
  deter, stoch, units, g = 16, 14, 6, 4
  dec = nets.make_backbone(nets.Spec('decoder', deter=deter), 'cnn',
                           options=dict(depth=4, decoder_stoch_units=units, decoder_blocks=g))
  q = dec.init(jax.random.PRNGKey(0), jnp.ones((3, deter + stoch)))
  out = dec.apply(q, jnp.ones((2, 3, deter + stoch)))
  assert out.shape == (2, 3, 64, 64, 3) and float(out.min()) >= 0 and float(out.max()) <= 1
  seed = 4 * 4 * c[-1]
  lin = lambda i, o: i * o + o
  expected = (g * (deter // g) * (seed // g) + seed           # block-linear of deter
              + lin(stoch, units) + units + lin(units, seed)  # stoch MLP (+ norm scale)
              + c[-1]                                          # seed norm
              + sum(25 * a * b + b + b for a, b in zip(c[::-1][:-1], c[::-1][1:]))
              + 25 * c[0] * 3 + 3)
  assert count(q) == expected


def test_conv_matches_flax():
  """nets.Conv is flax's nn.Conv (same parameter names, init and values, outputs and
  gradients); the 2x2 pool equals flax's."""
  import flax.linen as nn
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 8, 8, 3))
  ref = nn.Conv(5, (5, 5), padding='SAME', kernel_init=layers.dreamer_init())
  p = ref.init(jax.random.PRNGKey(1), x)
  loss = lambda f: lambda p, x: jnp.sum(jnp.sin(f(p, x)))
  want = jax.value_and_grad(loss(ref.apply), argnums=(0, 1))(p, x)
  conv = nets.Conv(5, 5)
  assert jax.tree.map(jnp.shape, conv.init(jax.random.PRNGKey(1), x)) == jax.tree.map(jnp.shape, p)
  np.testing.assert_array_equal(conv.init(jax.random.PRNGKey(1), x)['params']['kernel'],
                                p['params']['kernel'])
  got = jax.value_and_grad(loss(conv.apply), argnums=(0, 1))(p, x)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5), got, want)
  y = jax.random.normal(jax.random.PRNGKey(2), (2, 8, 8, 4))
  np.testing.assert_array_equal(nets.max_pool2(y), nn.max_pool(y, (2, 2), (2, 2)))


@pytest.mark.parametrize('kernel', [5, 3, 7])
def test_subpixel_conv_is_upsample_then_conv(kernel):
  """Conv(upsample=True) of x equals Conv of x nearest-2x upsampled (the direct form the
  decoder had): values and gradients, borders included, same parameters."""
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 6, 6, 5))
  up = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
  direct = nets.Conv(3, kernel)
  sub = nets.Conv(3, kernel, upsample=True)
  p = direct.init(jax.random.PRNGKey(1), up)
  p = jax.tree.map(lambda t: t + jax.random.normal(jax.random.PRNGKey(2), t.shape), p)
  assert jax.tree.map(jnp.shape, sub.init(jax.random.PRNGKey(1), x)) == jax.tree.map(jnp.shape, p)
  loss = lambda f, x: lambda p, x_: jnp.sum(jnp.sin(f(p, x_)))
  want = jax.value_and_grad(loss(direct.apply, up))(p, up)
  got = jax.value_and_grad(loss(sub.apply, x))(p, x)
  assert sub.apply(p, x).shape == (2, 12, 12, 3)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4), got, want)
  # The taps: each of the k taps per axis and phase lands on exactly one source offset.
  taps = nets.subpixel_taps(kernel)
  np.testing.assert_array_equal(taps.sum(1), np.ones((2, kernel)))
  with pytest.raises(ValueError, match='odd'):
    nets.subpixel_taps(4)


@pytest.mark.parametrize('kernel', [5, 3, 7])
def test_space_to_depth_conv_is_conv_then_pool(kernel):
  """Conv(pool=True) of x equals the 2x2 max-pool of Conv of x (the encoder's stage as the
  official code writes it): values and gradients, borders included, same parameters; on a
  flat image (tied outputs) values and parameter gradients."""
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 12, 8, 3))
  direct = nets.Conv(4, kernel)
  s2d = nets.Conv(4, kernel, pool=True)
  p = direct.init(jax.random.PRNGKey(1), x)
  p = jax.tree.map(lambda t: t + jax.random.normal(jax.random.PRNGKey(2), t.shape), p)
  assert jax.tree.map(jnp.shape, s2d.init(jax.random.PRNGKey(1), x)) == jax.tree.map(jnp.shape, p)
  loss = lambda f: lambda p, x_: jnp.sum(jnp.sin(f(p, x_)))
  want = jax.value_and_grad(loss(lambda p, x_: nets.max_pool2(direct.apply(p, x_))),
                            argnums=(0, 1))(p, x)
  got = jax.value_and_grad(loss(s2d.apply), argnums=(0, 1))(p, x)
  assert s2d.apply(p, x).shape == (2, 6, 4, 4)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4), got, want)
  # Each tap of each output phase reads exactly one input phase at one block offset.
  taps = nets.space_to_depth_taps(kernel)
  np.testing.assert_array_equal(taps.sum((1, 2)), np.ones((2, kernel)))
  with pytest.raises(ValueError, match='odd'):
    nets.space_to_depth_taps(4)
  with pytest.raises(ValueError, match='exclude'):
    nets.Conv(4, kernel, upsample=True, pool=True).init(jax.random.PRNGKey(1), x)
  # A flat image ties the outputs of each block: values and parameter gradients still agree.
  flat = jnp.full_like(x, 0.3)
  want = jax.value_and_grad(loss(lambda p, x_: nets.max_pool2(direct.apply(p, x_))))(p, flat)
  got = jax.value_and_grad(loss(s2d.apply))(p, flat)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4), got, want)


def test_cnn_decoder_subpixel_equals_direct():
  """The decoder with its sub-pixel convs is the decoder with upsample + conv: same parameter
  tree, same images (float32)."""
  feat = jax.random.normal(jax.random.PRNGKey(0), (3, 64 + 32))
  kw = dict(deter=64, image_shape=(32, 32, 3), depth=4, mults=(2, 2, 2), stoch_units=16, blocks=4)
  direct, sub = nets.ConvDecoder(**kw, subpixel=False), nets.ConvDecoder(**kw, subpixel=True)
  p = direct.init(jax.random.PRNGKey(1), feat)
  assert jax.tree.map(jnp.shape, sub.init(jax.random.PRNGKey(1), feat)) == jax.tree.map(jnp.shape, p)
  np.testing.assert_allclose(sub.apply(p, feat), direct.apply(p, feat), atol=1e-5)


def _conv_groups(fn, *args) -> list:
  """feature_group_count of every convolution in fn's lowered program."""
  text = jax.jit(fn).lower(*args).as_text()
  convs = text.count('stablehlo.convolution')
  groups = [int(g) for g in re.findall(r'feature_group_count = (\d+)', text)]
  return groups + [1] * (convs - len(groups))


def test_seed_conv_under_vmap_is_per_seed_plain_convs_with_the_same_values_and_grads():
  """Vmapped over 3 seeds (kernels and images batched), the loss and gradients of an encoder +
  decoder equal those of each seed computed alone (float32), and the vmapped program holds no
  grouped conv (JAX's own rule would make one with feature_group_count = 3)."""
  kw = dict(depth=4, mults=(2, 2, 2))
  enc = nets.ConvEncoder(**kw)
  dec = nets.ConvDecoder(deter=16, image_shape=(16, 16, 3), **kw, stoch_units=8, blocks=4)
  images = jax.random.randint(jax.random.PRNGKey(0), (3, 2, 16, 16, 3), 0, 255).astype(jnp.uint8)
  feat = jax.random.normal(jax.random.PRNGKey(1), (3, 2, 24))

  def init(key):
    k1, k2 = jax.random.split(key)
    return enc.init(k1, images[0]), dec.init(k2, feat[0])

  params = jax.vmap(init)(jax.random.split(jax.random.PRNGKey(2), 3))

  def loss(p, image, f):
    return (enc.apply(p[0], image) ** 2).mean() + (dec.apply(p[1], f) ** 2).mean()

  vmapped = jax.vmap(jax.value_and_grad(loss))
  v, g = vmapped(params, images, feat)
  for i in range(3):
    vi, gi = jax.value_and_grad(loss)(jax.tree.map(lambda x: x[i], params), images[i], feat[i])
    np.testing.assert_allclose(v[i], vi, rtol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a[i], b, rtol=1e-4, atol=1e-6), g, gi)
  assert set(_conv_groups(vmapped, params, images, feat)) == {1}
  # Unbatched kernels (a vmap over images only) keep JAX's rule: one conv per layer.
  p0 = jax.tree.map(lambda x: x[0], params[0])
  apply = jax.vmap(lambda image: enc.apply(p0, image))
  assert _conv_groups(apply, images) == [1] * len(kw['mults'])
  np.testing.assert_allclose(apply(images)[1], enc.apply(p0, images[1]), rtol=1e-5)


def test_cnn_decoder_needs_deter():
  with pytest.raises(ValueError, match='decoder.*deter'):
    nets.make_backbone('decoder', 'cnn')


@pytest.mark.parametrize('kind', ['kan', 'fastkan'])
def test_kan_image_modules_flatten_and_reshape(kind):
  enc = nets.make_backbone('encoder', kind, width=4, depth=1)
  img = jnp.zeros((2, 3, 64, 64, 3), jnp.uint8)
  p = enc.init(jax.random.PRNGKey(0), img)
  assert enc.apply(p, img).shape == (2, 3, 4)
  per_layer = kan.kan_param_count if kind == 'kan' else kan.fastkan_param_count
  assert count(p) == per_layer(64 * 64 * 3, 4)
  dec = nets.make_backbone('decoder', kind, width=4, depth=2)
  feat = jnp.ones((2, 3, 10))
  q = dec.init(jax.random.PRNGKey(0), feat)
  assert dec.apply(q, feat).shape == (2, 3, 64, 64, 3)
  flat = 64 * 64 * 3
  assert count(q) == per_layer(10, 4) + per_layer(4, 4) + 4 * flat + flat   # + Linear out


def test_grid_overrides_reach_the_layers():
  net = nets.make_backbone('reward', 'kan', 3, 1, dict(grid_size=5, order=2))
  p = net.init(jax.random.PRNGKey(0), jnp.ones((1, 4)))
  assert count(p) == kan.kan_param_count(4, 3, 5, 2)


def test_per_edge_spline_scale_is_trainable_and_counted():
  net = nets.make_backbone('actor', 'kan', 3, 1, dict(spline_scale='per_edge'))
  x = jnp.linspace(-3, 3, 8).reshape(2, 4)
  p = net.init(jax.random.PRNGKey(0), x)
  assert count(p) == kan.kan_param_count(4, 3, spline_scale='per_edge') == 4 * 3 * 13
  fixed = nets.make_backbone('actor', 'kan', width=3, depth=1)
  q = {'params': {'kan0': {k: v for k, v in p['params']['kan0'].items() if k != 'spline_scale'}}}
  # At init the per-edge scale equals the fixed w_s, so both layers compute the same function.
  np.testing.assert_allclose(net.apply(p, x), fixed.apply(q, x), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize('args,match', [
    (('reward', 'cnn', 8, 1), 'reward.*allowed: mlp, kan, fastkan'),
    (('encoder', 'mlp', 8, 1), 'encoder.*allowed: cnn, kan, fastkan'),
    (('actor', 'transformer', 8, 1), "actor.*'transformer'"),
    (('critic', 'mlp', 0, 1), 'critic: width'),
    (('continue', 'kan', 8, 0), 'continue: depth'),
    (('policy', 'mlp', 8, 1), "unknown module 'policy'"),
    (('sequence', 'mlp', 8, 1), 'never swapped'),
])
def test_bad_combinations_fail_at_build_time(args, match):
  with pytest.raises(ValueError, match=match):
    nets.make_backbone(*args)


def test_a_new_kind_is_a_class_and_one_line_in_the_table(monkeypatch):
  # A kind with options: its builder (one line in the table) and its table in the config;
  # the options reach the builder as keywords, and the size check runs once, in check_config.
  from mjx_kandreamer import agent as agent_lib
  from mjx_kandreamer import config
  seen = {}

  def linear(spec, bias=True):
    seen['bias'] = bias
    return layers.Linear(spec.width, spec.dtype, name=spec.module)

  monkeypatch.setitem(nets.BACKBONES, 'linear', {'vector': linear})
  assert nets.allowed_kinds('reward') == ('mlp', 'kan', 'fastkan', 'linear')
  assert 'linear' not in nets.allowed_kinds('encoder')
  schema = dict(config.schema(), **{'model.linear.bias': config.Key(bool, 'a bias term', (), True)})
  monkeypatch.setattr(config, 'schema', lambda: schema)
  table = 'model.linear={bias = false}'
  cfg = config.load('smoke', ['model.reward.kind=linear', 'model.reward.width=5', table])
  nets.check_config(cfg)
  agent = agent_lib.Agent(cfg, 6)
  counts = agent.param_counts(jax.eval_shape(agent.init_params, jax.random.PRNGKey(0)))
  assert seen == {'bias': False}
  assert counts['reward'] == agent.feat_size * 5 + 5 + 5 * 255 + 255
  with pytest.raises(config.ConfigError, match="model.encoder.kind: 'linear' is not allowed"):
    nets.check_config(config.load('smoke', ['model.encoder.kind=linear', table]))
  with pytest.raises(config.ConfigError, match="model.reward: width must be a positive"):
    nets.check_config(config.load('smoke', ['model.reward.kind=linear', 'model.reward.width=0',
                                            table]))
