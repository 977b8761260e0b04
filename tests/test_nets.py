"""The backbone factory: every allowed kind builds, runs and counts as expected; bad ones fail."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import kan, nets


def count(params):
  return sum(int(np.prod(p.shape)) for p in jax.tree_util.tree_leaves(params))


@pytest.mark.parametrize('module', nets.VECTOR_MODULES)
@pytest.mark.parametrize('kind', nets.VECTOR_KINDS)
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
  enc = nets.make_backbone('encoder', 'cnn', cnn_depth=4)
  img = jnp.zeros((3, 64, 64, 3), jnp.uint8)
  p = enc.init(jax.random.PRNGKey(0), img)
  feat = enc.apply(p, img)
  assert feat.shape == (3, 4 * 4 * 16)
  c = [8, 12, 16, 16]
  convs = 25 * 3 * c[0] + c[0] + sum(25 * a * b + b for a, b in zip(c[:-1], c[1:]))
  assert count(p) == convs + sum(c)     # + RMSNorm scales
  dec = nets.make_backbone('decoder', 'cnn', cnn_depth=4)
  q = dec.init(jax.random.PRNGKey(0), jnp.ones((3, 30)))
  out = dec.apply(q, jnp.ones((3, 30)))
  assert out.shape == (3, 64, 64, 3) and float(out.min()) >= 0 and float(out.max()) <= 1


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
  assert count(q) == per_layer(10, 4) + per_layer(4, 64 * 64 * 3)


def test_grid_overrides_reach_the_layers():
  net = nets.make_backbone('reward', 'kan', width=3, depth=1, grid_size=5, order=2)
  p = net.init(jax.random.PRNGKey(0), jnp.ones((1, 4)))
  assert count(p) == kan.kan_param_count(4, 3, 5, 2)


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
