"""Throughput of the fused training loop: collect + replay + learn, as train.py runs it.

python benchmarks/loop.py --configs baseline fkan_pred --out bench_loop.jsonl
python benchmarks/loop.py --configs smoke --iterations 8 --calls 2      # CPU
python benchmarks/loop.py --configs baseline --seeds 3   # 3 agents in one program (train.py --seeds)

Per config (own process): builds the agent, environments and replay as train.py does, jits
`make_train_step` over `--iterations` loop iterations, runs calls until the replay is ready
and one full call has trained, then times `--calls` calls (each synchronised). Reported:
FPS(Pol.) (env frames per second: agent steps x action repeat), FPS(Trn.) (replayed steps per
second: updates x B x T), updates per second, ms per call, and the environment's share,
from a separately jitted scan of the same number of vmapped env steps (policy excluded).
With --seeds K the state has a leading seed axis and the programs are vmapped over it, as
train.py --seeds runs them; FPS counts all K seeds' frames and updates, and the `_per_seed`
fields divide by K. With --eval, `fps_policy_with_eval` counts an evaluation's time too: the
separate program's seconds per run.eval_every frames, or, with impl.eval_in_loop, calls that
step the evaluations in flight beside the training environments.
"""

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _programs(cfg, seeds: int, iterations: int, total_steps: int):
  """(agent, env, initial state, jitted loop call, jitted host-driven update or None) as
  train.py builds them, vmapped over a leading seed axis where seeds > 1."""
  import jax
  from mjx_kandreamer import agent as agent_lib
  from mjx_kandreamer import loop
  from mjx_kandreamer import preflight
  from mjx_kandreamer.trainer import make_env
  env = make_env(cfg)
  agent = agent_lib.Agent(cfg, env.action_size)
  capacity = loop.replay_capacity(cfg, total_steps)
  batched = jax.vmap if seeds > 1 else (lambda f: f)
  slots = preflight.eval_slots(cfg, env.agent_steps_per_episode)
  state = jax.jit(batched(lambda k: loop.init_state(agent, env, cfg, capacity, k, slots)))(
      _keys(0, seeds))
  fused = cfg.impl.fuse_updates
  step = jax.jit(batched(loop.make_train_step(agent, env, cfg, iterations, fused)),
                 donate_argnums=0)
  update_step = (None if fused else
                 jax.jit(batched(loop.make_update_step(agent, cfg)), donate_argnums=0))
  return agent, env, state, step, update_step


def _keys(i: int, seeds: int):
  """One key per seed along the leading axis, or a plain key for one seed."""
  import jax
  return jax.random.split(jax.random.PRNGKey(i), seeds) if seeds > 1 else jax.random.PRNGKey(i)


def _env_seconds(env, env_state, seeds: int, iterations: int, repeats: int) -> float:
  """Median seconds of `iterations` vmapped env steps alone (random actions, every pixel
  summed so that none is skipped) in one jitted scan, after one warm call: the environment's
  share of a call."""
  import jax
  from benchmarks.common import random_steps, time_fn
  env_only = lambda s, key: random_steps(env, s, key, iterations)
  env_fn = jax.jit(jax.vmap(env_only) if seeds > 1 else env_only)
  return time_fn(env_fn, warmup=1, repeats=repeats,
                 make_args=lambda i: (env_state, _keys(i, seeds)))[0]


def _evaluation(agent, env, cfg, state, seeds: int) -> tuple:
  """(the state, its slots started where it has them; the seconds an evaluation adds outside
  the training calls). Separate program: the median of 3 warm synchronised calls of
  loop.make_evaluate. With impl.eval_in_loop: 0, and every slot starts playing, so that the
  timed calls carry them."""
  import jax
  from mjx_kandreamer import loop, parallel, trainer
  params = state.agent.params
  if state.evaluation is not None:
    start, _ = trainer.eval_programs(cfg, agent, env, parallel.Seeds(list(range(seeds))))
    ev = state.evaluation
    for s in range(ev.t.shape[-1]):
      ev = start(ev, params, s, _keys(100 + s, seeds))
    return state._replace(evaluation=jax.block_until_ready(ev)), 0.0
  evaluate = loop.make_evaluate(agent, env, cfg.run.eval_episodes, record=loop.video_frame)
  evaluate = jax.jit(jax.vmap(evaluate) if seeds > 1 else evaluate)
  times = []
  for i in range(4):
    t0 = time.perf_counter()
    jax.block_until_ready(evaluate(params, _keys(100 + i, seeds)))
    times.append(time.perf_counter() - t0)
  return state, statistics.median(times[1:])


def _record(name, overrides, cfg, seeds, iterations, calls, compile_s, times, updates, env_s,
            eval_s=None):
  """The JSON line: FPS(Pol.), FPS(Trn.), updates/s, the env's share, per seed too, and each
  timed call's seconds (their spread). With `eval_s`, FPS(Pol.) over an eval interval
  (run.eval_every frames of calls plus one evaluation's seconds outside them)."""
  import jax
  from benchmarks.common import device_name, peak_gib
  t = cfg.train
  med = statistics.median(times)
  n_up = statistics.median(updates) * seeds           # over all seeds
  frames = iterations * t.num_envs * cfg.env.action_repeat * seeds
  record = dict(config=name, overrides=list(overrides), device=device_name(), jax=jax.__version__,
                seeds=seeds, num_envs=t.num_envs, iterations=iterations, calls=calls,
                fused=cfg.impl.fuse_updates, train_ratio=t.train_ratio,
                compile_s=round(compile_s, 1), call_s=round(med, 3),
                call_s_each=[round(x, 3) for x in times], updates_per_call=n_up,
                fps_policy=round(frames / med, 1),
                fps_policy_per_seed=round(frames / seeds / med, 1),
                fps_train=round(n_up * t.batch_size * t.batch_length / med, 1),
                updates_per_s=round(n_up / med, 2),
                env_s_per_call=round(env_s, 3), env_share=round(env_s / med, 3),
                ms_per_update_excl_env=round(1e3 * (med - env_s) / n_up, 2) if n_up else None)
  if eval_s is not None:
    interval = cfg.run.eval_every * seeds / frames      # calls per evaluation
    record.update(eval_in_loop=cfg.impl.eval_in_loop, eval_s=round(eval_s, 3),
                  fps_policy_with_eval=round(frames * interval / (interval * med + eval_s), 1))
  peak = peak_gib()
  if peak is not None:
    record['peak_gib'] = peak
  return record


def run_one(name, overrides, iterations, calls, seeds=1, trace_dir=None, hlo_out=None,
            with_eval=False, replay_steps=0):
  """Compiles the loop call, runs it until the replay is ready and one call has trained,
  times `calls` calls, then the env alone; the JSON line (`_record`). With `with_eval`, the
  evaluation's cost too (`_evaluation`). The replay holds the benchmark's own steps, or
  `replay_steps` agent steps (all envs) where more: a whole run's replay."""
  import jax
  from benchmarks.common import device_trace, timing_lock
  from mjx_kandreamer import config, loop
  if seeds < 1:
    raise SystemExit(f'--seeds {seeds}: must be at least 1')
  cfg = config.load(name, overrides)
  if with_eval and not cfg.run.eval_every:
    raise SystemExit(f'--eval: {name} sets run.eval_every = 0 (no evaluation to time)')
  warm_calls = -(-loop.iterations_before_training(cfg) // iterations) + 1
  total = max(replay_steps, (warm_calls + calls) * iterations * cfg.train.num_envs)
  agent, env, state, step, update_step = _programs(cfg, seeds, iterations, total)
  first = (lambda x: x[0]) if seeds > 1 else (lambda x: x)
  t0 = time.perf_counter()
  step = step.lower(state).compile()
  compile_s = time.perf_counter() - t0
  if hlo_out:                      # the optimised program, for trace_summary.py --hlo
    with open(hlo_out, 'w') as f:
      f.write(step.as_text())

  def call(state):
    state, sums = step(state)
    if update_step is not None:
      for _ in range(loop.due_updates(state, cfg)):
        state, sums = update_step(state, sums)
    return state, jax.device_get(sums)

  with timing_lock():               # the device is shared with other benchmark processes
    for _ in range(warm_calls):
      state, sums = call(state)
    state, eval_s = (_evaluation(agent, env, cfg, state, seeds) if with_eval
                     else (state, None))
    times, updates = [], []
    for _ in range(calls):
      t0 = time.perf_counter()
      state, sums = call(state)
      times.append(time.perf_counter() - t0)
      updates.append(int(first(sums['updates'])))     # every seed follows one schedule
    if bool(state.nonfinite.any()):
      raise SystemExit('non-finite update during the benchmark')
    if trace_dir:                  # one more call, traced
      with device_trace(trace_dir):
        state, sums = call(state)
    env_s = _env_seconds(env, state.env_state, seeds, iterations, max(3, calls))
  return dict(_record(name, overrides, cfg, seeds, iterations, calls, compile_s, times, updates,
                      env_s, eval_s), replay_steps_per_env=loop.replay_capacity(cfg, total))


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--configs', nargs='+', default=['baseline'])
  p.add_argument('--set', dest='overrides', action='append', default=[])
  p.add_argument('--iterations', type=int, default=32, help='loop iterations per jitted call')
  p.add_argument('--calls', type=int, default=3, help='timed calls')
  p.add_argument('--seeds', type=int, default=1, help='agents vmapped in one program')
  p.add_argument('--replay-steps', type=int, default=0,
                 help="agent steps (all envs) the replay holds where more than the benchmark's "
                      "own: 125000 for a 250k-frame run's replay")
  p.add_argument('--out', default=None)
  p.add_argument('--trace', default=None, metavar='DIR',
                 help='also write a profiler trace of one more call to DIR/CONFIG')
  p.add_argument('--hlo', default=None, metavar='DIR',
                 help="also write the compiled call's optimised HLO to DIR/CONFIG.hlo.txt")
  p.add_argument('--eval', action='store_true',
                 help='also time the evaluation: fps_policy_with_eval (with impl.eval_in_loop, '
                      'the timed calls carry the evaluations in flight)')
  p.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args.child:
    name = args.configs[0]
    for path in (args.trace, args.hlo):
      if path:
        os.makedirs(path, exist_ok=True)
    print(json.dumps(run_one(name, args.overrides, args.iterations, args.calls, args.seeds,
                             os.path.join(args.trace, name) if args.trace else None,
                             os.path.join(args.hlo, f'{name}.hlo.txt') if args.hlo else None,
                             args.eval, args.replay_steps)))
    return
  from benchmarks.common import run_per_config
  extra = [a for flag in ('trace', 'hlo') if getattr(args, flag)
           for a in (f'--{flag}', getattr(args, flag))] + (['--eval'] if args.eval else [])
  run_per_config(__file__, args.configs,
                 ['--iterations', str(args.iterations), '--calls', str(args.calls),
                  '--seeds', str(args.seeds), '--replay-steps', str(args.replay_steps), *extra],
                 args.out,
                 args.overrides)


if __name__ == '__main__':
  main()
