"""The KAN edge functions a run writes (probe.py): the most varying edges on replayed latents,
phi on the layer's grid, and kan_functions.jsonl from a short CPU run."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

import train
from mjx_kandreamer import agent as agent_lib
from mjx_kandreamer import config, kan, probe, replay as replay_lib

KINDS = ['model.reward.kind="fastkan"', 'model.actor.kind="kan"']


def test_probe_picks_the_most_varying_edges_and_samples_their_phi():
  cfg = config.load('smoke', KINDS)
  assert probe.probed(cfg) == ('reward', 'actor')
  agent = agent_lib.Agent(cfg, 6)
  params = agent.init_params(jax.random.PRNGKey(0))
  m = cfg.model
  r = replay_lib.create(2, 8, 64, 6, m.deter, m.stoch, jnp.float32)
  k1, k2 = jax.random.split(jax.random.PRNGKey(1))
  r = r._replace(deter=jax.random.normal(k1, r.deter.shape),
                 stoch=jax.random.randint(k2, r.stoch.shape, 0, m.classes).astype(jnp.int8),
                 count=jnp.array(8, jnp.int32))
  out = jax.jit(probe.make_probe(cfg))(params, r, jax.random.PRNGKey(2), probe.no_edges(cfg))
  layer = params['actor']['actor']['kan0']
  top = np.asarray(out['actor']['top_edges'])
  x = np.asarray(out['actor']['x'])
  np.testing.assert_allclose(x[[0, -1]], cfg.model.kan.grid_range)
  full = kan.kan_edge_outputs(layer, jnp.broadcast_to(x[:, None], (len(x), m.deter + m.stoch * m.classes)),
                              **dict(cfg.model.kan))
  np.testing.assert_allclose(out['actor']['top_phi'], np.asarray(full)[:, top[:, 0], top[:, 1]].T,
                             rtol=1e-5, atol=1e-6)
  # The EDGES that vary most, then the DETER_EDGES that vary most of the others from the
  # deterministic inputs (rows below m.deter), each group in decreasing order.
  var, n = np.asarray(out['actor']['top_var']), probe.EDGES
  assert var.shape == (probe.SHOWN,) and len({tuple(e) for e in top}) == probe.SHOWN
  assert np.all(np.diff(var[:n]) <= 0) and np.all(np.diff(var[n:]) <= 0)
  assert np.all(top[n:, 0] < m.deter) and var[n:].max() <= var[:n].min()
  # Asked for given edges, it samples those.
  edges = {k: v['top_edges'][::-1] for k, v in out.items()}
  again = probe.make_probe(cfg)(params, r, jax.random.PRNGKey(2), edges)
  np.testing.assert_allclose(again['reward']['phi'], out['reward']['top_phi'][::-1], rtol=1e-6)


def test_a_kan_run_writes_its_edge_functions_at_every_evaluation(tmp_path, monkeypatch):
  # Begun by code that probed 6 edges per layer (its checkpoint keeps them), resumed here: the
  # next evaluation chooses SHOWN edges anew, kept from then on.
  logdir, cache = str(tmp_path / 'run'), str(tmp_path / 'xc')
  args = ['--config', 'smoke', '--logdir', logdir, '--set', 'run.log_every=80',
          '--set', 'run.eval_every=80', '--set', 'run.video_every=0', '--set',
          'train.replay_capacity=240', '--compile-cache', cache]
  with monkeypatch.context() as m:
    m.setattr(probe, 'DETER_EDGES', 0)
    m.setattr(probe, 'SHOWN', probe.EDGES)
    assert train.main(args + ['--steps', '80'] + [f'--set={k}' for k in KINDS]) == 0
  assert train.main(['--logdir', logdir, '--resume', '--steps', '240', '--compile-cache',
                     cache]) == 0
  with open(os.path.join(logdir, probe.FILE)) as f:
    lines = [json.loads(line) for line in f]
  assert [line['env_frames'] for line in lines] == [80, 160, 240]
  assert sorted(lines[0]['layers']) == ['actor/0', 'reward/0']
  for name in ('actor/0', 'reward/0'):
    old, a, b = (line['layers'][name] for line in lines)
    assert len(old['edges']) == probe.EDGES
    assert a['edges'] == b['edges'] and len(a['edges']) == probe.SHOWN    # kept for the run
    assert np.shape(b['phi']) == (probe.SHOWN, probe.POINTS) and len(b['output_var']) == probe.SHOWN
    assert a['phi'] != b['phi']                                              # they learn
  assert os.path.getsize(os.path.join(logdir, probe.FILE)) < 40_000


def test_top_edges_takes_the_deterministic_inputs_edges_after_the_largest():
  # var [D=40, O=3], deter = 8 (rows 0-7), distinct values: against a sort in numpy.
  var = np.random.default_rng(0).permutation(120).reshape(40, 3).astype(np.float32)
  var[:8] = var[:8] / 4 + 0.125      # the deterministic rows vary less (and tie no other)
  var[5, 2] = 1000                   # but for one, the largest of all
  top = np.asarray(probe.top_edges(jnp.asarray(var), 8)).tolist()
  order = [list(divmod(int(i), 3)) for i in np.argsort(-var.reshape(-1), kind='stable')]
  first = order[:probe.EDGES]
  rest = [e for e in order if e not in first and e[0] < 8][:probe.DETER_EDGES]
  assert first[0] == [5, 2] and top == first + rest
