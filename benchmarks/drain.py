"""The in-loop evaluation's drain against the separate evaluation program, step by step.

python benchmarks/drain.py --configs baseline fkan_vis --out drain.jsonl
python benchmarks/drain.py --configs smoke --repeats 1      # CPU

A run's last line drains its evaluations in flight (loop.make_eval_drain: S slots of E
environments, each slot's policy vmapped over its own parameters, stepped in a while loop until
every episode has ended); the separate program (loop.make_evaluate) plays E episodes with one
set of parameters in a scan. Per config, warm and synchronised, the median of
`--repeats` calls of each, with every slot started at step 0, so that both play whole episodes:
  drain          eval_drain of all S slots (the slots' parameters: the initial ones)
  evaluate       make_evaluate's E episodes
  env_nested     the drain's environments alone: a scan of vmap(vmap(env.step)) over [S, E]
  env_flat       the evaluation's alone: a scan of vmap(env.step) over [E]
each with its milliseconds per agent step. The env rows' actions are uniform random and every
pixel is summed, so that no render is skipped. No trace: a whole drain launches ~10k kernels
per agent step (gpu_hlo.py's count), ~5M in 500 steps, and a CPU profile of one runs out of
memory on a 24 GiB host.
"""

import argparse
import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def run_one(name: str, overrides: list, repeats: int) -> dict:
  """The JSON line of one config: each row's median seconds, range and ms per agent step."""
  import jax
  from benchmarks import common
  from mjx_kandreamer import config, loop, parallel, preflight, trainer
  from mjx_kandreamer.agent import Agent
  cfg = config.load(name, overrides + ['impl.eval_in_loop=true'])
  env = trainer.make_env(cfg)
  agent = Agent(cfg, env.action_size)
  steps, episodes = env.agent_steps_per_episode, cfg.run.eval_episodes
  slots = max(1, preflight.eval_slots(cfg, steps))
  key = jax.random.PRNGKey(0)
  state = jax.jit(lambda k: loop.init_state(agent, env, cfg, loop.replay_capacity(cfg, 0), k,
                                            slots))(key)
  params, idle = state.agent.params, state.evaluation
  start, drain = trainer.eval_programs(cfg, agent, env, parallel.Seeds([0]))

  def started(i):
    ev = jax.tree_util.tree_map(lambda x: x.copy(), idle)
    for s in range(slots):
      ev = start(ev, params, s, jax.random.PRNGKey(100 * i + s))
    return (ev,)

  evaluate = jax.jit(loop.make_evaluate(agent, env, episodes, record=loop.video_frame))
  env_scan = jax.jit(lambda s, k: common.random_steps(env, s, k, steps))
  shaped = lambda lead, i: jax.tree_util.tree_map(
      lambda x: x.reshape(lead + x.shape[1:]),
      jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(i), math.prod(lead))))
  rows = {
      'drain': (drain, started),
      'evaluate': (evaluate, lambda i: (params, jax.random.PRNGKey(i))),
      'env_nested': (env_scan, lambda i: (shaped((slots, episodes), i), jax.random.PRNGKey(i))),
      'env_flat': (env_scan, lambda i: (shaped((episodes,), i), jax.random.PRNGKey(i))),
  }
  record = dict(config=name, overrides=overrides, device=common.device_name(),
                commit=common.commit(), slots=slots, envs_per_slot=episodes, steps=steps)
  for row, (fn, make_args) in rows.items():
    med, times = common.time_fn(fn, warmup=1, repeats=repeats, make_args=make_args)
    record[row] = dict(median_s=round(med, 3), range_s=[round(min(times), 3),
                                                        round(max(times), 3)],
                       ms_per_step=round(1000 * med / steps, 2))
  return record


def main(argv=None) -> int:
  from benchmarks import common
  p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  p.add_argument('--configs', nargs='+', default=['baseline'])
  p.add_argument('--set', dest='overrides', action='append', default=[])
  p.add_argument('--repeats', type=int, default=3, help='timed calls of each row')
  p.add_argument('--out', default=None)
  a = p.parse_args(argv)
  for name in a.configs:
    record = run_one(name, a.overrides, a.repeats)
    print(json.dumps(record), flush=True)
    common.write_jsonl(a.out, record)
  return 0


if __name__ == '__main__':
  sys.exit(main())
