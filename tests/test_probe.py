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


def test_a_kan_run_writes_its_edge_functions_at_every_evaluation(tmp_path):
  logdir = str(tmp_path / 'run')
  args = ['--config', 'smoke', '--steps', '160', '--logdir', logdir, '--set', 'run.log_every=80',
          '--set', 'run.eval_every=80', '--set', 'run.video_every=0', '--set',
          'train.replay_capacity=80', '--compile-cache', 'none']
  assert train.main(args + [f'--set={k}' for k in KINDS]) == 0
  with open(os.path.join(logdir, probe.FILE)) as f:
    lines = [json.loads(line) for line in f]
  assert [line['env_frames'] for line in lines] == [80, 160]
  assert sorted(lines[0]['layers']) == ['actor/0', 'reward/0']
  for name in ('actor/0', 'reward/0'):
    a, b = lines[0]['layers'][name], lines[1]['layers'][name]
    assert a['edges'] == b['edges'] and len(a['edges']) == probe.SHOWN    # kept for the run
    assert np.shape(b['phi']) == (probe.SHOWN, probe.POINTS) and len(b['output_var']) == probe.SHOWN
    assert a['phi'] != b['phi']                                              # they learn
  assert os.path.getsize(os.path.join(logdir, probe.FILE)) < 40_000


def test_a_resume_forgets_probed_edges_of_another_count(tmp_path):
  # A checkpoint of a run begun by a probe of 6 edges per layer: the resumed run's next
  # evaluation chooses SHOWN anew (its probe program takes SHOWN); SHOWN edges are kept.
  from mjx_kandreamer import checkpoint, trainer

  class Placement:                 # one device: the restored state stays where it is
    put = staticmethod(lambda state: state)

  ckpt = checkpoint.Checkpointer(str(tmp_path / 'checkpoints'), keep=2)
  state = {'w': jnp.arange(3.0)}
  for frames, count in ((80, probe.EDGES), (160, probe.SHOWN)):
    host = {'iterations': frames // 8, 'evals': 1, 'kan_edges': [{'reward': [[0, 1]] * count}]}
    ckpt.save(frames, state, host)
    restored, got = trainer.restore(ckpt, state, str(tmp_path), Placement, [str(tmp_path)])
    np.testing.assert_array_equal(restored['w'], state['w'])
    assert got['iterations'] == frames // 8
    assert got.get('kan_edges') == (None if count != probe.SHOWN else host['kan_edges'])
  ckpt.close()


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
