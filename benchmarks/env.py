"""Frames per second of the walker: rendering alone, physics alone, physics + render.

python benchmarks/env.py --sizes 1 16 256 1024 4096 --out bench_env.jsonl
python benchmarks/env.py --sizes 16 4096 --parts render step   # beside others: BENCH_LOCK

Each measurement runs `--scan` agent steps (or frames) inside one jitted lax.scan over a
vmapped batch, warm, synchronised, the median of `--repeats` calls. An agent step is
action_repeat x 10 physics steps and one rendered frame. Also the latency of one jitted agent
step (one call, no scan) at `--latency-envs` environments.
"""

import argparse
import datetime

import jax
import jax.numpy as jnp

import os
import sys
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import envs
from envs.walker import RENDER_BACKENDS
from benchmarks.common import (add_matmul_precision_flag, commit, device_name, device_trace,
                               matmul_precision_option, random_steps, time_fn, timing_lock,
                               write_jsonl)


def render_loop(env, states, length: int):
  """`length` renders of every env's frame (states batched over envs) in one lax.scan: what
  the render part times (gpu_hlo.py --render compiles the same)."""
  def body(i, _):
    data = states.pipeline_state
    # A different pose each iteration so XLA cannot hoist the render out of the loop.
    data = data.replace(geom_xpos=data.geom_xpos + 1e-4 * i.astype(jnp.float32))
    # The sum over every pixel keeps XLA from computing only the pixels a slice would read.
    return i + 1, jnp.sum(jax.vmap(env.render)(data), dtype=jnp.int32)
  return jax.lax.scan(body, jnp.zeros((), jnp.int32), None, length=length)[1]


def _args(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--env', default='walker_walk')
  p.add_argument('--sizes', type=int, nargs='+', default=[1, 16, 256])
  p.add_argument('--scan', type=int, default=10, help='agent steps per timed call')
  p.add_argument('--repeats', type=int, default=5)
  p.add_argument('--parts', nargs='+', default=['render', 'physics', 'step'],
                 choices=['render', 'physics', 'step'])
  p.add_argument('--latency-envs', type=int, default=16)
  p.add_argument('--solver-iterations', type=int, default=None,
                 help="default: the env's (envs.make); 100 for MuJoCo's")
  p.add_argument('--ls-iterations', type=int, default=None,
                 help="default: the env's (envs.make); 50 for MuJoCo's")
  add_matmul_precision_flag(p)
  p.add_argument('--render-backend', default='xla', choices=RENDER_BACKENDS,
                 help="envs.make's render_backend")
  p.add_argument('--out', default=None, help='append JSON lines here')
  p.add_argument('--trace', default=None, metavar='DIR',
                 help='after timing, a device trace of one call of each (size, part) into DIR/SIZE_PART '
                      '(benchmarks/profiling/trace_summary.py DIR/SIZE_PART --updates 1)')
  p.add_argument('--hlo', default=None, metavar='DIR',
                 help="write each (size, part)'s optimised HLO to DIR/SIZE_PART.hlo.txt: what "
                      "a trace's fusion names compute")
  return p.parse_args(argv)


def _make_env(args):
  """envs.make with the solver, precision and render options of the command line."""
  solver = {k: v for k, v in (('solver_iterations', args.solver_iterations),
                              ('ls_iterations', args.ls_iterations)) if v is not None}
  if args.matmul_precision is not None:
    solver['matmul_precision'] = matmul_precision_option(args.matmul_precision)
  return envs.make(args.env, render_backend=args.render_backend, **solver)


def _parts(env, scan: int) -> dict:
  """{part: jitted function of the batched reset states (and a key)}: `scan` renders, physics
  steps, or whole env steps in one lax.scan."""
  def run_physics(states, key):
    def body(data, k):
      a = jax.random.uniform(k, (data.qpos.shape[0], env.action_size), minval=-1, maxval=1)
      data, r = jax.vmap(env.physics_step)(data, a)
      return data, r.sum()
    return jax.lax.scan(body, states.pipeline_state, jax.random.split(key, scan))

  return {'render': jax.jit(lambda states: render_loop(env, states, scan)),
          'physics': jax.jit(run_physics),
          'step': jax.jit(lambda states, key: random_steps(env, states, key, scan))}


def _compiled(env, args) -> list:
  """(size, part, compiled, call args) of every timed program, all compiled before any is
  timed: beside other benchmark processes (together.sh) no compile of this one then runs
  while any of them times. Writes each one's HLO with --hlo."""
  fns, reset = _parts(env, args.scan), jax.jit(jax.vmap(env.reset))
  runs = []
  for n in args.sizes:
    states = reset(jax.random.split(jax.random.PRNGKey(n), n))
    for part in args.parts:
      call_args = (states,) if part == 'render' else (states, jax.random.PRNGKey(1))
      runs.append((n, part, fns[part].lower(*call_args).compile(), call_args))
      if args.hlo:
        os.makedirs(args.hlo, exist_ok=True)
        with open(os.path.join(args.hlo, f'{n}_{part}.hlo.txt'), 'w') as f:
          f.write(runs[-1][2].as_text())
  return runs


def main(argv=None):
  args = _args(argv)
  env = _make_env(args)
  dev, rev = device_name(), commit()
  base = dict(bench='env', env=args.env, device=dev, commit=rev,
              date=datetime.date.today().isoformat(), action_repeat=env.action_repeat,
              solver_iterations=int(env.mj_model.opt.iterations),
              ls_iterations=int(env.mj_model.opt.ls_iterations),
              matmul_precision=str(env.matmul_precision), render_backend=args.render_backend)
  print(f'# device: {dev}  commit: {rev}  solver iterations {base["solver_iterations"]}, '
        f'ls {base["ls_iterations"]}, matmul precision {base["matmul_precision"]}, '
        f'render {args.render_backend}')
  print(f'{"part":8s} {"envs":>6s} {"frames/s":>12s} {"ms/call":>9s}')
  runs = _compiled(env, args)
  latency_n = args.latency_envs
  latency_args = (jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), latency_n)),
                  jnp.zeros((latency_n, env.action_size)))
  step = jax.jit(jax.vmap(env.step)).lower(*latency_args).compile()
  with timing_lock():
    for n, part, compiled, call_args in runs:
      med, times = time_fn(compiled, *call_args, repeats=args.repeats)
      fps = n * args.scan / med
      print(f'{part:8s} {n:6d} {fps:12.0f} {1e3 * med:9.2f}', flush=True)
      write_jsonl(args.out, dict(base, part=part, num_envs=n, scan=args.scan,
                                 frames_per_s=fps, median_s=med, times_s=times))
    med, times = time_fn(step, *latency_args, repeats=max(args.repeats, 10))
    if args.trace:
      for size, part, compiled, call_args in runs:
        with device_trace(os.path.join(args.trace, f'{size}_{part}')):
          jax.block_until_ready(compiled(*call_args))
  print(f'latency of one agent step at {latency_n} envs: {1e3 * med:.2f} ms')
  write_jsonl(args.out, dict(base, part='step_latency', num_envs=latency_n, median_s=med,
                             times_s=times))


if __name__ == '__main__':
  main()
