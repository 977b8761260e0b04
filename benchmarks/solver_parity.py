"""qpos error against dm_control after one control step, for several MJX solver settings.

python benchmarks/solver_parity.py --settings 100,50 4,8 2,5   (needs the test extra)

For each (iterations, ls_iterations): a random-action rollout of 8 envs x 26 steps
(action_repeat 1); each visited state is copied into dm_control, stepped one control step with
the same action, and max |qpos difference| is recorded. Prints the distribution. A faster
solver setting is only acceptable with its distribution written down (envs/walker.py).

On a machine without dm_control (a GPU host, say), record there and compare where it is:

python benchmarks/solver_parity.py --settings 10,4 --matmul-precision default --record gpu.npz
python benchmarks/solver_parity.py --compare gpu.npz
"""

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs
from benchmarks.common import add_matmul_precision_flag, matmul_precision_option


def rollout(iterations, ls_iterations, matmul_precision='highest', num_envs=8, num_steps=26,
            seed=0):
  """MJX's side: the states visited (qpos, qvel, qacc_warmstart), the actions and the qpos
  one control step later, for the steps that did not start a new episode."""
  env = envs.make('walker_walk', action_repeat=1, image_size=8, solver_iterations=iterations,
                  ls_iterations=ls_iterations, matmul_precision=matmul_precision)
  step = jax.jit(jax.vmap(env.step))
  state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), num_envs))
  rng = np.random.default_rng(seed)
  rec = {k: [] for k in ('qpos', 'qvel', 'qacc_warmstart', 'action', 'after')}
  for _ in range(num_steps):
    action = rng.uniform(-1, 1, (num_envs, env.action_size)).astype(np.float32)
    before = jax.tree_util.tree_map(np.asarray, state.pipeline_state)
    state = step(state, jnp.asarray(action))
    after, first = np.asarray(state.pipeline_state.qpos), np.asarray(state.info['is_first'])
    for i in np.flatnonzero(~first):
      for k in ('qpos', 'qvel', 'qacc_warmstart'):
        rec[k].append(getattr(before, k)[i])
      rec['action'].append(action[i])
      rec['after'].append(after[i])
  return {k: np.stack(v) for k, v in rec.items()}, env.n_substeps


def compare(rec, n_substeps, seed=0):
  """dm_control's side: max |qpos difference| per recorded state."""
  from dm_control import suite
  dm = suite.load('walker', 'walk', task_kwargs={'random': seed})
  errors = []
  for i in range(len(rec['action'])):
    with dm.physics.reset_context():
      dm.physics.data.qpos[:] = rec['qpos'][i]
      dm.physics.data.qvel[:] = rec['qvel'][i]
    dm.physics.data.qacc_warmstart[:] = rec['qacc_warmstart'][i]
    dm.physics.set_control(rec['action'][i])
    dm.physics.step(int(n_substeps))
    errors.append(np.abs(dm.physics.data.qpos - rec['after'][i]).max())
  return np.array(errors)


def qpos_errors(iterations, ls_iterations, matmul_precision='highest', **kw):
  rec, n_substeps = rollout(iterations, ls_iterations, matmul_precision, **kw)
  return compare(rec, n_substeps)


def _row(name, e):
  q = np.quantile(e, [0.5, 0.9, 0.99, 1.0])
  return f'{name:>16s} {len(e):4d} ' + ' '.join(f'{v:9.2e}' for v in q)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--settings', nargs='+', default=['100,50', '10,10', '4,8', '2,5'])
  add_matmul_precision_flag(p, default='highest')
  p.add_argument('--record', default=None, metavar='NPZ',
                 help="save MJX's side (no dm_control needed) for --compare elsewhere")
  p.add_argument('--compare', default=None, metavar='NPZ', help='compare a --record file')
  args = p.parse_args(argv)
  header = f'{"setting":>16s} {"n":>4s} {"median":>9s} {"p90":>9s} {"p99":>9s} {"max":>9s}'
  if args.compare:
    if not os.path.isfile(args.compare):
      p.error(f'--compare {args.compare}: no such file')
    data = np.load(args.compare, allow_pickle=False)
    meta = json.loads(str(data['meta']))
    print(f'# recorded on {meta["device"]} (jax {meta["jax"]}), matmul precision '
          f'{meta["matmul_precision"]}')
    print(header)
    for s in meta['settings']:
      rec = {k: data[f'{s}/{k}'] for k in ('qpos', 'qvel', 'qacc_warmstart', 'action', 'after')}
      print(_row(s, compare(rec, meta['n_substeps'])), flush=True)
    return
  precision = matmul_precision_option(args.matmul_precision)
  settings = []
  for s in args.settings:
    try:
      it, ls = (int(x) for x in s.split(','))
    except ValueError:
      p.error(f'--settings {s!r}: expected ITERATIONS,LS_ITERATIONS, e.g. 10,4')
    settings.append((s, it, ls))
  if args.record:
    arrays, n_substeps = {}, None
    for s, it, ls in settings:
      rec, n_substeps = rollout(it, ls, precision)
      arrays.update({f'{s}/{k}': v for k, v in rec.items()})
      print(f'recorded {s}: {len(rec["action"])} states', flush=True)
    from benchmarks.common import device_name
    meta = dict(device=device_name(), jax=jax.__version__, matmul_precision=str(precision),
                settings=[s for s, _, _ in settings], n_substeps=n_substeps)
    np.savez_compressed(args.record, meta=json.dumps(meta), **arrays)
    return
  print(header)
  for s, it, ls in settings:
    print(_row(s, qpos_errors(it, ls, precision)), flush=True)


if __name__ == '__main__':
  main()
