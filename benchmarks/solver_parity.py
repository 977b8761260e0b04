"""qpos error against dm_control after one control step, for several MJX solver settings.

python benchmarks/solver_parity.py --settings 100,50 4,8 2,5   (needs the test extra)

For each (iterations, ls_iterations): a random-action rollout of 8 envs x 26 steps
(action_repeat 1); each visited state is copied into dm_control, stepped one control step with
the same action, and max |qpos difference| is recorded. Prints the distribution. A faster
solver setting is only acceptable with its distribution written down (envs/walker.py).
"""

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs


def qpos_errors(iterations, ls_iterations, num_envs=8, num_steps=26, seed=0):
  from dm_control import suite
  env = envs.make('walker_walk', action_repeat=1, image_size=8, solver_iterations=iterations,
                  ls_iterations=ls_iterations)
  step = jax.jit(jax.vmap(env.step))
  state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), num_envs))
  dm = suite.load('walker', 'walk', task_kwargs={'random': seed})
  rng = np.random.default_rng(seed)
  errors = []
  for _ in range(num_steps):
    action = rng.uniform(-1, 1, (num_envs, env.action_size)).astype(np.float32)
    before = jax.tree_util.tree_map(np.asarray, state.pipeline_state)
    state = step(state, jnp.asarray(action))
    after, first = np.asarray(state.pipeline_state.qpos), np.asarray(state.info['is_first'])
    for i in range(num_envs):
      if first[i]:
        continue
      with dm.physics.reset_context():
        dm.physics.data.qpos[:] = before.qpos[i]
        dm.physics.data.qvel[:] = before.qvel[i]
      dm.physics.data.qacc_warmstart[:] = before.qacc_warmstart[i]
      dm.physics.set_control(action[i])
      dm.physics.step(env.n_substeps)
      errors.append(np.abs(dm.physics.data.qpos - after[i]).max())
  return np.array(errors)


def main():
  p = argparse.ArgumentParser()
  p.add_argument('--settings', nargs='+', default=['100,50', '10,10', '4,8', '2,5'])
  args = p.parse_args()
  print(f'{"iters,ls":>9s} {"n":>4s} {"median":>9s} {"p90":>9s} {"p99":>9s} {"max":>9s}')
  for s in args.settings:
    it, ls = (int(x) for x in s.split(','))
    e = qpos_errors(it, ls)
    q = np.quantile(e, [0.5, 0.9, 0.99, 1.0])
    print(f'{s:>9s} {len(e):4d} ' + ' '.join(f'{v:9.2e}' for v in q), flush=True)


if __name__ == '__main__':
  main()
