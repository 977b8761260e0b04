"""Trips of MJX's constraint solver per physics step, under a few action policies.

python benchmarks/solver_trips.py                       # walker_walk, 16 envs x 200 agent steps
python benchmarks/solver_trips.py --envs 4 --steps 20   # a quick look

MJX's solver is a while loop that stops when the improvement or the gradient falls below the
tolerance, or at `opt.iterations` (10 here). Under vmap the loop runs until the slowest world
stops, so a batch's physics costs as many trips as its slowest world needs: the cost of a step
depends on the states the policy visits. This counts, for each physics substep, every world's
trips (the solver's `solver_niter` when its loop ends, read through a host callback placed
after each `jax.lax.while_loop` whose carry holds one) and reports the batch's trips (the
maximum over its worlds) and the worlds' mean, with a histogram of the batch's trips.
"""

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
from envs import collect  # noqa: E402

_WHILE_LOOP = jax.lax.while_loop


def _counting(recorded: list):
  """jax.lax.while_loop, plus a host callback appending the solver's trip count to `recorded`
  where the carry is the solver's (it has `solver_niter`). Under vmap the callback runs once
  per world; being ordered, the calls come in program order: the batch's worlds, step after
  step."""
  def while_loop(cond, body, init):
    out = _WHILE_LOOP(cond, body, init)
    if hasattr(out, 'solver_niter'):
      jax.debug.callback(lambda n: recorded.append(int(n)), out.solver_niter, ordered=True)
    return out
  return while_loop


def trips(env, policy_name: str, num_envs: int, num_steps: int, seed: int = 0) -> np.ndarray:
  """int [physics steps, num_envs]: each world's solver trips at every physics substep of
  `num_steps` agent steps (the env's physics alone, from its reset states: no episode ends,
  no pixels) under the named envs.collect policy, in one jitted scan."""
  policy = collect.make_policy(policy_name, env.action_size)
  data = jax.jit(jax.vmap(env.reset_data))(jax.random.split(jax.random.PRNGKey(seed), num_envs))
  physics = jax.vmap(lambda d, a: env.physics_step(d, a)[0])

  def body(d, inputs):
    t, key = inputs
    return physics(d, policy(key, t, num_envs)), None

  keys = jax.random.split(jax.random.PRNGKey(seed + 1), num_steps)
  recorded = []
  jax.lax.while_loop = _counting(recorded)       # traced into the scan below
  try:
    out, _ = jax.jit(lambda d: jax.lax.scan(body, d, (jnp.arange(num_steps), keys)))(data)
    jax.block_until_ready(out)
    jax.effects_barrier()
  finally:
    jax.lax.while_loop = _WHILE_LOOP
  control_steps = num_steps * env.action_repeat * num_envs
  if not recorded or len(recorded) % control_steps:
    raise RuntimeError(f'solver_trips: {len(recorded)} solver counts for {control_steps} control '
                       'steps of the worlds, not a whole number per step: this MJX solves '
                       'otherwise than counted here')
  return np.asarray(recorded).reshape(-1, num_envs)


def summary(counts: np.ndarray, cap: int) -> dict:
  """The batch's trips (max over worlds) per physics step: mean and histogram 0..cap; the
  worlds' own mean."""
  batch = counts.max(axis=1)
  return {'physics_steps': int(counts.shape[0]), 'batch_trips_mean': round(float(batch.mean()), 2),
          'world_trips_mean': round(float(counts.mean()), 2),
          'batch_trips_histogram': np.bincount(batch, minlength=cap + 1).tolist()}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--env', default='walker_walk')
  p.add_argument('--envs', type=int, default=16, help='worlds stepped together (train.num_envs)')
  p.add_argument('--steps', type=int, default=200, help='agent steps per policy')
  p.add_argument('--policies', nargs='+', default=['random', 'sine', 'zero'],
                 choices=collect.POLICIES)
  args = p.parse_args(argv)
  env = envs.make(args.env)
  cap = int(env.mj_model.opt.iterations)
  for name in args.policies:
    row = summary(trips(env, name, args.envs, args.steps), cap)
    print(json.dumps({'env': args.env, 'policy': name, 'envs': args.envs, 'agent_steps': args.steps,
                      'solver_iterations': cap, **row}), flush=True)
  return 0


if __name__ == '__main__':
  sys.exit(main())
