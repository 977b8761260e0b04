"""Timing helpers shared by the benchmarks: warm up, synchronise, median of repeats."""

import json
import os
import platform
import statistics
import subprocess
import time

import jax


def device_name() -> str:
  d = jax.devices()[0]
  kind = getattr(d, 'device_kind', d.platform)
  if d.platform == 'cpu':
    return f'cpu ({os.cpu_count()} cores, {platform.processor() or platform.machine()})'
  return kind


def commit() -> str:
  """BENCH_COMMIT when set (the device machine's copy of the tree may carry a stale .git),
  else the checkout's HEAD."""
  if os.environ.get('BENCH_COMMIT'):
    return os.environ['BENCH_COMMIT']
  try:
    return subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], capture_output=True,
                          text=True, check=True, cwd=os.path.dirname(__file__)).stdout.strip()
  except Exception:  # not a checkout
    return 'unknown'


def time_fn(fn, *args, warmup=2, repeats=10):
  """Median wall seconds of fn(*args), each call synchronised with block_until_ready."""
  for _ in range(warmup):
    jax.block_until_ready(fn(*args))
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  return statistics.median(times), times


def write_jsonl(path, record):
  if path:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, 'a') as f:
      f.write(json.dumps(record) + '\n')
