"""Timing helpers shared by the benchmarks: warm up, synchronise, median of repeats."""

import contextlib
import json
import os
import platform
import statistics
import subprocess
import time

import jax


def add_matmul_precision_flag(parser, default=None):
  """--matmul-precision: the env's float32 matmul precision (envs.base.MATMUL_PRECISIONS), or
  'none' for JAX's default (TF32 on GPUs). Read it back with `matmul_precision_option`."""
  from envs.base import MATMUL_PRECISIONS
  parser.add_argument('--matmul-precision', default=default, choices=('none',) + MATMUL_PRECISIONS,
                      help="the env's float32 matmul precision (default: the env's, 'highest'); "
                           "'none' for JAX's default (TF32 on GPUs)")


def matmul_precision_option(value):
  """The env's matmul_precision option for a --matmul-precision value ('none': None)."""
  return None if value == 'none' else value


def device_name() -> str:
  d = jax.devices()[0]
  kind = getattr(d, 'device_kind', d.platform)
  if d.platform == 'cpu':
    return f'cpu ({os.cpu_count()} cores, {platform.processor() or platform.machine()})'
  return kind


def commit() -> str:
  """BENCH_COMMIT when set (a tree that differs from any commit, named by hand: 'a434111+masked'),
  else the code's commit as a run records it, short (provenance.short)."""
  if os.environ.get('BENCH_COMMIT'):
    return os.environ['BENCH_COMMIT']
  from mjx_kandreamer import provenance
  return provenance.short(provenance.code_version())


def time_fn(fn, *args, warmup=2, repeats=10, make_args=None):
  """Median wall seconds of fn(*args), each call synchronised with block_until_ready. With
  `make_args`, call i takes make_args(i) instead, made and ready before its clock starts (for
  a fn that donates its arguments)."""
  call_args = (lambda i: args) if make_args is None else make_args
  for i in range(warmup):
    jax.block_until_ready(fn(*call_args(i)))
  times = []
  for i in range(warmup, warmup + repeats):
    a = jax.block_until_ready(call_args(i))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*a))
    times.append(time.perf_counter() - t0)
  return statistics.median(times), times


def random_steps(env, states, key, steps: int):
  """(states, per-step pixel sums) after `steps` steps of the environments `states` (batched
  over their leading axes: [N], or [S, E] nested) with uniform random actions, in one
  lax.scan; every pixel is summed so that no render is skipped: the environments' share of a
  program, timed alone."""
  import jax.numpy as jnp
  lead, step = states.reward.shape, env.step
  for _ in lead:
    step = jax.vmap(step)

  def body(s, k):
    a = jax.random.uniform(k, lead + (env.action_size,), minval=-1, maxval=1)
    s = step(s, a)
    return s, jnp.sum(s.obs, dtype=jnp.int32)

  return jax.lax.scan(body, states, jax.random.split(key, steps))


_barrier_passed = False


def compile_barrier():
  """With BENCH_BARRIER=N, BENCH_BARRIER_DIR and BENCH_TOKEN set (together.sh sets them), marks
  this command ready in that folder and waits until all N commands are: then no command times while another still compiles
  (compiles load the host's cores, which launch-bound timings feel, and autotune on the
  device). together.sh marks a command ready when it exits too, so one that fails does not
  hold the others; BENCH_BARRIER_TIMEOUT (s, default 900) bounds the wait. Once per process."""
  global _barrier_passed
  n, token = int(os.environ.get('BENCH_BARRIER', '0')), os.environ.get('BENCH_TOKEN')
  folder = os.environ.get('BENCH_BARRIER_DIR')
  if _barrier_passed or n <= 1 or not token or not folder:
    return
  _barrier_passed = True
  open(os.path.join(folder, f'ready.{token}'), 'a').close()
  deadline = time.monotonic() + float(os.environ.get('BENCH_BARRIER_TIMEOUT', '900'))
  while time.monotonic() < deadline:
    if sum(f.startswith('ready.') for f in os.listdir(folder)) >= n:
      return
    time.sleep(0.5)
  print(f'compile_barrier: timed out waiting for {n} commands in {folder}', flush=True)


@contextlib.contextmanager
def timing_lock():
  """Holds the file lock named by BENCH_LOCK (when set) while timing: several benchmark
  processes may then compile side by side (host CPU work) and take turns on the device. The
  first entry waits at compile_barrier() for the other commands to finish compiling."""
  compile_barrier()
  path = os.environ.get('BENCH_LOCK')
  if not path:
    yield
    return
  import fcntl
  with open(path, 'a') as f:
    fcntl.flock(f, fcntl.LOCK_EX)
    try:
      yield
    finally:
      fcntl.flock(f, fcntl.LOCK_UN)


@contextlib.contextmanager
def device_trace(folder):
  """A JAX profiler trace of the block into `folder`, with the perfetto JSON that
  benchmarks/profiling/trace_summary.py reads (kernel count, busy time, top kernels)."""
  import jax.profiler
  with jax.profiler.trace(folder, create_perfetto_trace=True):
    yield


def action_size(cfg) -> int:
  """The action size of the config's task (the walker's 6, MetaWorld Reach's 4)."""
  from mjx_kandreamer.trainer import make_env
  return make_env(cfg).action_size


def write_jsonl(path, record):
  if path:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, 'a') as f:
      f.write(json.dumps(record) + '\n')


def peak_gib():
  """Peak device memory of this process in GiB, or None where the backend does not say."""
  stats = jax.devices()[0].memory_stats() or {}
  if 'peak_bytes_in_use' not in stats:
    return None
  return round(stats['peak_bytes_in_use'] / 2 ** 30, 2)


def run_per_config(script: str, configs, child_args, out_path, overrides=()) -> list[dict]:
  """Runs `script --child --configs NAME *child_args --set O ...` in a fresh process per config
  (so peak memory and compilation are per config), reads the JSON line it prints, stamps it
  with the commit, date and command, appends it to `out_path` and echoes it. A failed child
  is reported with its stderr and skipped."""
  import datetime
  import sys
  sets = [a for o in overrides for a in ('--set', o)]
  rows = []
  for name in configs:
    cmd = [sys.executable, os.path.abspath(script), '--child', '--configs', name, *child_args,
           *sets]
    out = subprocess.run(cmd, capture_output=True, text=True)
    lines = [l for l in out.stdout.splitlines() if l.startswith('{')]
    if out.returncode or not lines:
      print(f'{name}: failed (rc {out.returncode})\n{out.stderr[-3000:]}', flush=True)
      continue
    rec = json.loads(lines[-1])
    rec.update(commit=commit(), date=datetime.date.today().isoformat(),
               command=f'python benchmarks/{os.path.basename(script)} ' + ' '.join(sys.argv[1:]))
    write_jsonl(out_path, rec)
    rows.append(rec)
    print(json.dumps(rec), flush=True)
  return rows
