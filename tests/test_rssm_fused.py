"""The posterior scan with a hand-written backward (rssm_fused.py) and its steps as Pallas
kernels (rssm_pallas.py, interpret mode here): the same values and gradients as autodiff of
rssm.observe, resets mid-sequence and a live start state included."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import rssm as rssm_lib
from mjx_kandreamer import rssm_fused, rssm_pallas

D, H, S, C, G, A, E = 16, 8, 4, 3, 4, 2, 5
# Sizes the Triton kernels can block (powers of two >= 16): deter / blocks 32, hidden 16,
# classes 16; with small tiles, so that every kernel runs on several programs.
PALLAS_SIZES = dict(D=64, H=16, S=4, C=16, G=2)
PALLAS_OPTIONS = dict(core_tile=16, post_tile=16, post_k_split=4, latents_per_program=2,
                      bwd_tile=16, k_chunk=16)


def _make(d, h, s, c, g):
  net = rssm_lib.RSSM(deter=d, hidden=h, stoch=s, classes=c, blocks=g)
  state = rssm_lib.RSSMState(jnp.zeros((2, d)), jnp.zeros((2, s, c)))
  params = net.init(jax.random.PRNGKey(0), state, jnp.zeros((2, A)), jnp.zeros((2, E)),
                    jnp.zeros((2,), bool), jax.random.PRNGKey(1))
  # Non-zero biases and norm scales, so that every term of the backward is exercised.
  leaves, tree = jax.tree_util.tree_flatten(params)
  keys = jax.random.split(jax.random.PRNGKey(2), len(leaves))
  leaves = [x + 0.3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)]
  return net, jax.tree_util.tree_unflatten(tree, leaves)


@pytest.fixture(scope='module')
def model():
  return _make(D, H, S, C, G)


@pytest.fixture(scope='module')
def pallas_model():
  return _make(*(PALLAS_SIZES[k] for k in 'DHSCG'))


def _inputs(net, b, t):
  d, s, c = net.deter, net.stoch, net.classes
  acts = jax.random.normal(jax.random.PRNGKey(5), (b, t, A))
  embs = jax.random.normal(jax.random.PRNGKey(6), (b, t, E))
  # Row 0 starts from the given state (no reset at t = 0); rows reset mid-sequence.
  first = jnp.zeros((b, t), bool).at[1:, 0].set(True).at[0, 3].set(True).at[2, 4].set(True)
  start = rssm_lib.RSSMState(jax.random.normal(jax.random.PRNGKey(7), (b, d)),
                             jax.nn.one_hot(jax.random.randint(jax.random.PRNGKey(8), (b, s), 0, c), c))
  return acts, embs, first, start


def _loss_fn(net, first, impl):
  b, t = first.shape
  d, s, c = net.deter, net.stoch, net.classes
  shapes = [(b, t, d), (b, t, s, c), (b, t, s, c), (b, t, s, c), (b, d), (b, s, c)]
  w = [jax.random.normal(jax.random.PRNGKey(10 + i), s) for i, s in enumerate(shapes)]

  def loss(p, e, a, s0):
    if impl == 'autodiff':
      out = rssm_lib.observe(net, p, s0, a, e, first, jax.random.PRNGKey(9), unroll=2)
    else:
      out = rssm_fused.observe_fused(net, p, s0, a, e, first, jax.random.PRNGKey(9), unroll=2,
                                     impl=impl, pallas_options=PALLAS_OPTIONS if impl == 'pallas' else None)
    states, post, prior, last = out
    value = (jnp.sum(states.deter * w[0]) + jnp.sum(states.stoch * w[1]) + jnp.sum(post * w[2])
             + jnp.sum(jnp.tanh(prior) * w[3]) + jnp.sum(last.deter * w[4])
             + jnp.sum(last.stoch * w[5]))
    return value, out
  return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True))


def _compare(net, params, impl, b=3, t=6, atol=2e-5):
  acts, embs, first, start = _inputs(net, b, t)
  (v_ref, out_ref), g_ref = _loss_fn(net, first, 'autodiff')(params, embs, acts, start)
  (v_new, out_new), g_new = _loss_fn(net, first, impl)(params, embs, acts, start)
  for r, n in zip(jax.tree_util.tree_leaves(out_ref), jax.tree_util.tree_leaves(out_new)):
    np.testing.assert_allclose(n, r, rtol=1e-5, atol=atol)
  flat_ref, tree_ref = jax.tree_util.tree_flatten(g_ref)
  flat_new, tree_new = jax.tree_util.tree_flatten(g_new)
  assert tree_ref == tree_new
  for r, n in zip(flat_ref, flat_new):
    scale = float(jnp.max(jnp.abs(r))) + 1e-6
    assert float(jnp.max(jnp.abs(n - r))) <= 2e-5 * scale + atol, (scale, float(jnp.max(jnp.abs(n - r))))
  d_start = g_ref[3]
  assert float(jnp.max(jnp.abs(d_start.deter))) > 1e-3      # the start state's gradient is live
  assert float(jnp.max(jnp.abs(d_start.stoch))) > 1e-3


def test_manual_backward_equals_autodiff(model):
  net, params = model
  _compare(net, params, 'manual')


def test_pallas_steps_equal_autodiff(pallas_model):
  # Values and gradients through the five kernels (interpret mode), 3 rows padded to 16.
  net, params = pallas_model
  _compare(net, params, 'pallas', b=3, t=5)


def test_pallas_forward_equals_the_manual_step(pallas_model):
  # Kernel by kernel the same arithmetic as forward_step: its outputs and residuals agree.
  net, params = pallas_model
  dims = rssm_fused.dims_of(net)
  impl = rssm_pallas.step_impl(dims, **PALLAS_OPTIONS)
  w = rssm_fused.step_weights(params, dims)
  kw = impl.prepare(w, dims)
  r = 5
  ks = jax.random.split(jax.random.PRNGKey(4), 6)
  state = rssm_lib.RSSMState(jax.random.normal(ks[0], (r, dims.deter)),
                             jax.nn.one_hot(jax.random.randint(ks[1], (r, dims.stoch), 0, dims.classes), dims.classes))
  keep = jnp.array([[1.0], [0.0], [1.0], [1.0], [0.0]])
  a_feat = jax.random.normal(ks[2], (r, dims.hidden))
  e_proj = jax.random.normal(ks[3], (r, dims.hidden))
  gumbel = jax.random.gumbel(ks[4], (r, dims.stoch, dims.classes))
  ref = rssm_fused.forward_step(w, dims, state.deter, state.stoch, keep, a_feat, e_proj, gumbel)
  carry, new, logits, res = jax.jit(lambda c: impl.forward(kw, dims, c, keep, a_feat, e_proj, gumbel))(
      impl.init(kw, dims, state))
  got = (new.deter, new.stoch, logits, rssm_pallas.to_residuals(res, dims, r))
  for n, rf in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)):
    np.testing.assert_allclose(n, rf, rtol=1e-5, atol=1e-5)
  assert carry.state.deter.shape == (16, dims.deter)       # the carry keeps its padded rows


def test_default_tiles_shrink_to_fit_and_are_the_defaults_at_the_paper_sizes():
  paper = rssm_fused.Dims(2048, 256, 32, 16, 8, 0.01, jnp.bfloat16)
  assert rssm_pallas.resolve(paper, rssm_pallas.Options())._asdict() == dict(
      rssm_pallas.DEFAULTS, num_warps=4, num_stages=1)
  small = rssm_fused.Dims(*(PALLAS_SIZES[k] for k in 'DHSCG'), 0.01, jnp.float32)
  opts = rssm_pallas.resolve(small, rssm_pallas.Options(core_tile=16))
  assert (opts.core_tile, opts.post_tile, opts.bwd_tile, opts.k_chunk) == (16, 32, 32, 16)
  rssm_pallas.check_dims(small, opts)


def test_pallas_sizes_are_checked(model):
  net, _ = model                       # deter / blocks = 4, hidden = 8: not Triton blocks
  with pytest.raises(ValueError, match='model.deter / model.blocks'):
    rssm_pallas.step_impl(rssm_fused.dims_of(net))
  dims = rssm_fused.dims_of(_make(*(PALLAS_SIZES[k] for k in 'DHSCG'))[0])
  with pytest.raises(ValueError, match='core_tile'):
    rssm_pallas.step_impl(dims, core_tile=64)
  with pytest.raises(ValueError, match='post_k_split'):
    rssm_pallas.step_impl(dims, post_tile=16, bwd_tile=16, post_k_split=3)


def test_backward_step_is_the_vjp_of_forward_step(model):
  # The hand-written chain rule of one step against jax.vjp of the step's own forward.
  net, params = model
  dims = rssm_fused.dims_of(net)
  w = rssm_fused.step_weights(params, dims)
  r = 4
  ks = jax.random.split(jax.random.PRNGKey(3), 8)
  deter = jax.random.normal(ks[0], (r, D))
  stoch = jax.nn.softmax(jax.random.normal(ks[1], (r, S, C)))
  keep = jnp.array([[1.0], [0.0], [1.0], [1.0]])
  a_feat = jax.random.normal(ks[2], (r, H))
  e_proj = jax.random.normal(ks[3], (r, H))
  gumbel = jax.random.gumbel(ks[4], (r, S, C))
  cts = (jax.random.normal(ks[5], (r, D)), jax.random.normal(ks[6], (r, S, C)),
         jax.random.normal(ks[7], (r, S, C)))

  def f(h, z):
    h2, _, logits, res = rssm_fused.forward_step(w, dims, h, z, keep, a_feat, e_proj, gumbel)
    probs = dists_probs(logits)
    return h2, probs, logits        # the straight-through sample's gradient is that of probs
  dists_probs = lambda l: (1 - dims.unimix) * jax.nn.softmax(l, -1) + dims.unimix / C
  _, vjp = jax.vjp(f, deter, stoch)
  ref = vjp(cts)
  _, _, _, res = rssm_fused.forward_step(w, dims, deter, stoch, keep, a_feat, e_proj, gumbel)
  got = rssm_fused.backward_step(w, dims, res, *cts)
  for n, rf in zip(got, ref):
    np.testing.assert_allclose(n, rf, rtol=1e-5, atol=1e-5)
  assert np.all(np.asarray(got[0][1]) == 0)               # the reset row passes nothing back


def test_bad_impl_and_layers_are_named(model):
  net, params = model
  acts, embs, first, start = _inputs(net, 2, 3)
  with pytest.raises(ValueError, match='train.observe_impl'):
    rssm_fused.observe_fused(net, params, start, acts, embs, first, jax.random.PRNGKey(0),
                             impl='cuda')
  deep = rssm_lib.RSSM(deter=D, hidden=H, stoch=S, classes=C, blocks=G, obs_layers=2)
  with pytest.raises(ValueError, match='model.obs_layers'):
    rssm_fused.dims_of(deep)


def test_bf16_runs_on_the_cpu_when_the_scan_unrolls_whole():
  # XLA:CPU has no top-level bf16 x bf16 -> f32 product (mixed.py); with the scan unrolled
  # whole (unroll >= T) the products leave the loop. Both forms must still run, and agree.
  net = rssm_lib.RSSM(deter=64, hidden=16, stoch=4, classes=16, blocks=2, dtype=jnp.bfloat16)
  state = rssm_lib.RSSMState(jnp.zeros((2, 64)), jnp.zeros((2, 4, 16)))
  params = net.init(jax.random.PRNGKey(0), state, jnp.zeros((2, A)), jnp.zeros((2, E)),
                    jnp.zeros((2,), bool), jax.random.PRNGKey(1))
  acts, embs, first, start = _inputs(net, 2, 3)
  grads = {}
  for impl in ('manual', 'pallas'):
    def loss(p):
      states, post, _, _ = rssm_fused.observe_fused(net, p, start, acts, embs, first,
                                                    jax.random.PRNGKey(9), unroll=4, impl=impl,
                                                    pallas_options=PALLAS_OPTIONS)
      return jnp.sum(states.deter) + jnp.sum(post)
    grads[impl] = jax.jit(jax.grad(loss))(params)
  for a, b in zip(jax.tree_util.tree_leaves(grads['manual']), jax.tree_util.tree_leaves(grads['pallas'])):
    assert np.all(np.isfinite(np.asarray(a)))
    np.testing.assert_allclose(b, a, rtol=2e-2, atol=2e-2 * (float(jnp.max(jnp.abs(a))) + 1e-6))


def test_config_names_the_size_the_kernels_cannot_block():
  # Checked when the config loads, before anything is built: smoke's classes = 4.
  from mjx_kandreamer import config
  with pytest.raises(config.ConfigError, match='model.classes'):
    config.load('smoke', ['train.observe_impl=pallas'])
  with pytest.raises(config.ConfigError, match='model.obs_layers'):
    config.load('smoke', ['train.observe_impl=manual', 'model.obs_layers=2'])
  config.load('smoke', ['train.observe_impl=pallas', 'model.classes=16', 'model.blocks=2'])


def test_pallas_scan_under_vmap_equals_each_seed_alone(pallas_model):
  # train.py --seeds K vmaps the update: the kernels' batching rule adds the seeds to their grids.
  net, params = pallas_model
  acts, embs, first, start = _inputs(net, 2, 3)
  keys = jax.random.split(jax.random.PRNGKey(3), 2)

  def run(p, key):
    states, post, _, _ = rssm_fused.observe_fused(net, p, start, acts, embs, first, key,
                                                  unroll=1, impl='pallas',
                                                  pallas_options=PALLAS_OPTIONS)
    return states.deter, post
  stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, 1.1 * x]), params)
  both = jax.jit(jax.vmap(run))(stacked, keys)
  for i, scale in enumerate((1.0, 1.1)):
    alone = jax.jit(run)(jax.tree_util.tree_map(lambda x: scale * x, params), keys[i])
    for b, a in zip(both, alone):
      np.testing.assert_allclose(b[i], a, rtol=1e-5, atol=1e-5)
