"""B-spline and RBF bases against scipy and their formulas; KAN / FastKAN layers."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.interpolate import BSpline

from mjx_kandreamer import kan


@pytest.mark.parametrize('grid_size,order', [(8, 3), (5, 2), (4, 1)])
def test_bspline_basis_matches_scipy(grid_size, order):
  lo, hi = -5.0, 5.0
  x = np.random.default_rng(0).uniform(lo, hi, 500).astype(np.float32)
  ours = np.asarray(kan.bspline_basis(x, lo, hi, grid_size, order))
  assert ours.shape == (500, grid_size + order) and ours.dtype == np.float32
  h = (hi - lo) / grid_size
  knots = lo + h * np.arange(-order, grid_size + order + 1)
  for j in range(grid_size + order):
    ref = BSpline.basis_element(knots[j:j + order + 2], extrapolate=False)(x.astype(np.float64))
    ref = np.nan_to_num(ref)
    np.testing.assert_allclose(ours[:, j], ref, atol=1e-5)
  np.testing.assert_allclose(ours.sum(-1), 1.0, atol=1e-5)   # partition of unity inside


@pytest.mark.parametrize('grid_size,order', [(8, 3), (5, 2), (4, 1), (3, 0)])
def test_bspline_basis_gradient_matches_scipy(grid_size, order):
  """The basis' gradient against scipy's derivative of each basis element, for float32 and
  bf16 inputs, and zero where the input is clamped (the clamp's edges themselves, where the
  derivative is one-sided, are left out)."""
  lo, hi = -5.0, 5.0
  x = np.random.default_rng(2).uniform(lo - 1, hi + 1, 400).astype(np.float32)
  w = np.random.default_rng(3).normal(size=grid_size + order).astype(np.float32)
  h = (hi - lo) / grid_size
  knots = lo + h * np.arange(-order, grid_size + order + 1)
  for dtype in (jnp.float32, jnp.bfloat16):
    xd = jnp.asarray(x, dtype)
    grad = jax.grad(lambda v: jnp.sum(kan.bspline_basis(v, lo, hi, grid_size, order) @ w))(xd)
    assert grad.dtype == dtype
    xs = np.asarray(xd.astype(jnp.float32), np.float64)
    ref = np.zeros_like(xs)
    if order > 0:
      for j in range(grid_size + order):
        element = BSpline.basis_element(knots[j:j + order + 2], extrapolate=False)
        ref += w[j] * np.nan_to_num(element.derivative()(xs))
    ref = np.where((xs > lo) & (xs < hi), ref, 0.0)
    scale = np.abs(ref).max() if order > 0 else 1.0
    tol = 1e-5 if dtype == jnp.float32 else 1e-2
    off_edges = (xs != lo) & (xs != hi)
    np.testing.assert_allclose(np.asarray(grad, np.float64)[off_edges], ref[off_edges],
                               atol=tol * scale)


def test_bspline_basis_of_order_zero_opens_each_interval_at_its_knot():
  """Order 0 is the indicator of [t_j, t_j+1): at a knot the interval to its right, at hi the
  last one (including knots whose float32 value rounds, like -0.6)."""
  lo, hi, g = -1.0, 1.0, 5
  knots = np.asarray(lo + (hi - lo) / g * np.arange(g + 1), np.float32)
  basis = np.asarray(kan.bspline_basis(knots, lo, hi, g, 0))
  np.testing.assert_array_equal(basis, np.eye(g, dtype=np.float32)[list(range(g)) + [g - 1]])


def test_bspline_basis_is_clamped_and_float32():
  lo, hi = -5.0, 5.0
  inside = kan.bspline_basis(jnp.array([lo, hi]), lo, hi, 8, 3)
  outside = kan.bspline_basis(jnp.array([-50.0, 50.0], jnp.bfloat16), lo, hi, 8, 3)
  assert outside.dtype == jnp.float32
  np.testing.assert_allclose(outside, inside, atol=1e-6)
  np.testing.assert_allclose(np.asarray(outside).sum(-1), 1.0, atol=1e-5)


def test_rbf_basis_matches_formula():
  x = np.random.default_rng(1).uniform(-3, 3, (4, 7)).astype(np.float32)
  ours = np.asarray(kan.rbf_basis(jnp.asarray(x, jnp.bfloat16), -2.0, 2.0, 8))
  assert ours.shape == (4, 7, 8) and ours.dtype == np.float32
  mu = np.linspace(-2, 2, 8)
  h = 4.0 / 7.0
  xb = np.asarray(jnp.asarray(x, jnp.bfloat16).astype(jnp.float32), np.float64)
  ref = np.exp(-(((xb[..., None] - mu) / h) ** 2))
  np.testing.assert_allclose(ours, ref, atol=1e-6)


def test_rbf_basis_gradient_matches_formula():
  """d/dx sum_k w_k exp(-z_k^2) = sum_k w_k (-2 z_k / h) exp(-z_k^2), z_k = (x - mu_k)/h,
  checked in float64 numpy for float32 and bf16 inputs."""
  x = np.random.default_rng(4).uniform(-3, 3, 300).astype(np.float32)
  w = np.random.default_rng(5).normal(size=8).astype(np.float32)
  mu, h = np.linspace(-2, 2, 8), 4.0 / 7.0
  for dtype, tol in ((jnp.float32, 1e-5), (jnp.bfloat16, 1e-2)):
    xd = jnp.asarray(x, dtype)
    grad = jax.grad(lambda v: jnp.sum(kan.rbf_basis(v, -2.0, 2.0, 8) @ w))(xd)
    assert grad.dtype == dtype
    z = (np.asarray(xd.astype(jnp.float32), np.float64)[:, None] - mu) / h
    ref = (w * (-2 * z / h) * np.exp(-z * z)).sum(-1)
    np.testing.assert_allclose(np.asarray(grad, np.float64), ref, atol=tol * np.abs(ref).max())


def _count(params):
  return sum(int(np.prod(p.shape)) for p in jax.tree_util.tree_leaves(params))


@pytest.mark.parametrize('layer,count', [
    (kan.KAN(20), kan.kan_param_count(37, 20)),
    (kan.FastKAN(20), kan.fastkan_param_count(37, 20)),
])
def test_layer_shapes_and_parameter_counts(layer, count):
  x = jnp.ones((2, 3, 37), jnp.float32)
  params = layer.init(jax.random.PRNGKey(0), x)
  assert _count(params) == count
  y = layer.apply(params, x)
  assert y.shape == (2, 3, 20) and y.dtype == jnp.float32
  names = {'/'.join(str(k.key) for k in path) for path, _ in
           jax.tree_util.tree_flatten_with_path(params)[0]}
  # Fixed parts (grid, centres, bandwidth, w_s) are not trainable parameters.
  assert not any(n for n in names if 'grid' in n or 'centre' in n or 'spline_scale' in n)


def test_kan_init_statistics():
  params = kan.KAN(512).init(jax.random.PRNGKey(0), jnp.ones((1, 256)))['params']
  std = float(np.std(np.asarray(params['base_weight'])))
  assert abs(std - 0.5 / np.sqrt(256)) < 0.05 * 0.5 / np.sqrt(256)


@pytest.mark.parametrize('layer', [kan.KAN(16, dtype=jnp.bfloat16), kan.FastKAN(16, dtype=jnp.bfloat16)])
def test_bf16_compute_and_far_inputs_have_finite_gradients(layer):
  x = jnp.array([[-1e4, -6.0, 0.0, 6.0, 1e4, 3.0]], jnp.float32)
  params = layer.init(jax.random.PRNGKey(0), x)
  for leaf in jax.tree_util.tree_leaves(params):
    assert leaf.dtype == jnp.float32
  loss = lambda p, x: jnp.sum(layer.apply(p, x).astype(jnp.float32) ** 2)
  gp, gx = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, x)
  assert layer.apply(params, x).dtype == jnp.bfloat16
  for leaf in jax.tree_util.tree_leaves((gp, gx)):
    assert np.all(np.isfinite(np.asarray(leaf, np.float32)))


@pytest.mark.parametrize('first,second', [
    (kan.KAN(8), kan.KAN(1)),
    # The RMSNorm of a single feature is only its sign: the 1-D input layer goes without it.
    (kan.FastKAN(8, input_norm=False), kan.FastKAN(1)),
])
def test_small_network_fits_sine(first, second):
  class Net(nn.Module):
    first: nn.Module
    second: nn.Module

    def __call__(self, x):
      return self.second(self.first(x))

  x = jnp.linspace(-2, 2, 256)[:, None]
  y = jnp.sin(np.pi * x / 2)
  net = Net(first, second)
  params = net.init(jax.random.PRNGKey(0), x)
  opt = optax.adam(1e-2)
  state = opt.init(params)

  @jax.jit
  def step(params, state):
    loss, g = jax.value_and_grad(lambda p: jnp.mean((net.apply(p, x) - y) ** 2))(params)
    updates, state = opt.update(g, state)
    return optax.apply_updates(params, updates), state, loss

  for _ in range(400):
    params, state, loss = step(params, state)
  assert float(loss) < 1e-3, f'{type(first).__name__} MSE {float(loss):.2e}'


def test_bad_basis_arguments():
  with pytest.raises(ValueError, match='grid_size'):
    kan.bspline_basis(jnp.zeros(3), -1, 1, 0, 3)
  with pytest.raises(ValueError, match='hi > lo'):
    kan.rbf_basis(jnp.zeros(3), 1, -1, 8)


@pytest.mark.parametrize('layer,edges,options', [
    (kan.KAN(5, spline_scale='per_edge'), kan.kan_edge_outputs, {}),
    (kan.KAN(5, grid_size=5, order=2), kan.kan_edge_outputs, dict(grid_size=5, order=2)),
    (kan.FastKAN(5), kan.fastkan_edge_outputs, {}),
    (kan.FastKAN(5, input_norm=False), kan.fastkan_edge_outputs, dict(input_norm=False)),
])
def test_edge_outputs_sum_to_the_layers_output(layer, edges, options):
  # y_o = sum_i phi_oi(x_i) (+ the FastKAN base bias): the per-edge functions report.py draws
  # are the layer's own.
  x = jax.random.normal(jax.random.PRNGKey(0), (7, 4)) * 2.0
  params = layer.init(jax.random.PRNGKey(1), x)['params']
  params = jax.tree.map(lambda p: p + 0.1 * jax.random.normal(jax.random.PRNGKey(2), p.shape), params)
  per_edge = edges(params, x, **options)
  bias = params['base']['bias'] if 'base' in params else 0.0
  assert per_edge.shape == (7, 4, 5)
  np.testing.assert_allclose(per_edge.sum(1) + bias, layer.apply({'params': params}, x),
                             rtol=1e-5, atol=1e-5)


def test_fastkan_rbf_curves_are_its_rbf_branch():
  layer = kan.FastKAN(3, input_norm=False)
  x = jnp.linspace(-2, 2, 9)[:, None] * jnp.ones((1, 4))        # every input at the grid value
  params = layer.init(jax.random.PRNGKey(1), x)['params']
  curves = kan.fastkan_rbf_curves(params, jnp.linspace(-2, 2, 9))
  base = jax.nn.silu(x)[..., None] * params['base']['kernel']
  np.testing.assert_allclose(curves, kan.fastkan_edge_outputs(params, x, input_norm=False) - base,
                             rtol=1e-5, atol=1e-6)
