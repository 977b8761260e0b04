"""Everything a run checks before it trains, so that bad input fails in one line and changes
nothing: the config and overrides, the logdir, the replay against the memory there is, the
time a CPU-only machine would take; and the dry run (parameter counts) and the compilation
cache, which come before training too.
"""

from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp

from mjx_kandreamer import config, loop
from mjx_kandreamer import replay as replay_lib
from mjx_kandreamer.agent import Agent


class UsageError(Exception):
  """A bad argument, config or logdir: the driver prints it in one line and exits 2."""


def configure_compile_cache(choice):
  """Points JAX's persistent compilation cache at `choice` ("none": off; None: the
  environment's JAX_COMPILATION_CACHE_DIR, else ~/.cache/mjx-kandreamer/xla), so that a run
  after the first on a machine loads its programs instead of compiling them. JAX opens its
  cache once, at the first compile, so the choice also resets it: a program compiled earlier
  in the process (a driver called twice, a test) does not keep another folder in use."""
  from jax.experimental.compilation_cache import compilation_cache
  compilation_cache.reset_cache()
  if choice == 'none':
    jax.config.update('jax_enable_compilation_cache', False)
    return
  path = choice or os.environ.get('JAX_COMPILATION_CACHE_DIR') or os.path.join(
      os.path.expanduser('~'), '.cache', 'mjx-kandreamer', 'xla')
  jax.config.update('jax_enable_compilation_cache', True)
  jax.config.update('jax_compilation_cache_dir', path)


def load_config(name, overrides, steps=None, seed=None, resume_logdir=None):
  """The run's config: `name` (default baseline) with the overrides; to resume, the
  config.json the run in `resume_logdir` wrote, with the overrides (a `name` that gives
  another config is an error naming the keys that differ)."""
  overrides = list(overrides)
  if steps is not None:
    overrides.append(f'run.steps={steps}')
  if seed is not None:
    overrides.append(f'run.seed={seed}')
  if resume_logdir is None:
    return config.load(name or 'baseline', overrides)
  path = os.path.join(resume_logdir, 'config.json')
  if not os.path.isfile(path):
    raise UsageError(f'--resume: no config.json in {resume_logdir}')
  cfg = config.load_run(path, overrides)
  if name is not None:
    diff = config.differences(config.load(name, overrides), cfg)
    if diff:
      raise UsageError(f'--resume: --config {name} differs from the run\'s own config '
                       f'({cfg.name}, {path}) in {", ".join(diff[:6])}'
                       + (f' and {len(diff) - 6} more' if len(diff) > 6 else '')
                       + '; leave out --config to continue the run as it was')
  return cfg


def default_logdir(cfg) -> str:
  """Where a run goes without --logdir: runs/CONFIG-seedN."""
  return os.path.join('runs', f'{cfg.name}-seed{cfg.run.seed}')


def checkpoint_steps(logdir: str) -> list[int]:
  """The env frames of the checkpoints in logdir (folder names), without opening them."""
  folder = os.path.join(logdir, 'checkpoints')
  names = os.listdir(folder) if os.path.isdir(folder) else []
  return sorted(int(n) for n in names if n.isdigit())


def check_logdir(path: str, resume: bool):
  """UsageError where `path` cannot hold this run; creates nothing."""
  if os.path.exists(path) and not os.path.isdir(path):
    raise UsageError(f'--logdir {path} exists and is not a directory')
  has_run = bool(checkpoint_steps(path))
  if has_run and not resume:
    raise UsageError(f'{path} already holds a run; pass --resume to continue it or choose '
                     'another --logdir')
  if resume and not has_run:
    raise UsageError(f'--resume: no checkpoint in {path}')


def prepare_logdir(path: str) -> bool:
  """Creates the logdir and proves it writable, before anything is compiled; returns whether
  it created the folder (`unprepare_logdir` then removes it where a later check fails)."""
  created = not os.path.isdir(path)
  try:
    os.makedirs(path, exist_ok=True)
    probe = os.path.join(path, '.write-test')
    with open(probe, 'w') as f:
      f.write('ok')
    os.remove(probe)
  except OSError as e:
    raise UsageError(f'--logdir {path} is not writable: {e}') from None
  return created


def unprepare_logdir(path: str, created: bool):
  """Removes the logdir `prepare_logdir` created, where it is still empty."""
  if created and os.path.isdir(path) and not os.listdir(path):
    os.rmdir(path)


def frames_per_iteration(cfg) -> int:
  """Env frames of one loop iteration: every environment's agent step, action_repeat frames."""
  return cfg.train.num_envs * cfg.env.action_repeat


def log_iterations(cfg) -> int:
  """Loop iterations per metric line: run.log_every env frames, rounded down (at least 1)."""
  return max(1, cfg.run.log_every // frames_per_iteration(cfg))


MAX_EVAL_SLOTS = 2     # each slot costs a policy step and its environments in every iteration


def eval_slots(cfg, agent_steps_per_episode: int) -> int:
  """Evaluations in flight at once with impl.eval_in_loop (0 without it): an evaluation starts
  after a metric line and needs m = ceil(episode / line) lines; starts are at least g =
  eval_every // line frames lines apart (at least 1), so ceil(m / g) slots never run out.
  At most MAX_EVAL_SLOTS: where more would be needed, the trainer drains the slots in flight
  (their environments stepped alone) before it starts another."""
  if not (cfg.impl.eval_in_loop and cfg.run.eval_every):
    return 0
  line = log_iterations(cfg)
  lines = -(-agent_steps_per_episode // line)
  gap = max(1, cfg.run.eval_every // (line * frames_per_iteration(cfg)))
  return min(MAX_EVAL_SLOTS, -(-lines // gap))


def call_iterations(cfg) -> int:
  """Loop iterations per jitted call: the largest divisor of a metric line's iterations not
  above impl.call_iterations, so that metric lines are whole calls."""
  n, most = log_iterations(cfg), cfg.impl.call_iterations
  return max(d for d in range(1, min(n, most) + 1) if n % d == 0)


def total_iterations(cfg) -> int:
  """Loop iterations of the run: run.steps env frames rounded up to whole calls (the run
  stops exactly there; `steps_note` says so where that is past run.steps)."""
  per_call = call_iterations(cfg) * frames_per_iteration(cfg)
  return -(-cfg.run.steps // per_call) * call_iterations(cfg)


def total_frames(cfg) -> int:
  """The env frames the run trains for: total_iterations x frames per iteration."""
  return total_iterations(cfg) * frames_per_iteration(cfg)


def first_update_frames(cfg) -> int:
  """The env frames at which the first update trains (loop.iterations_before_training)."""
  return loop.iterations_before_training(cfg) * frames_per_iteration(cfg)


def training_note(cfg) -> str | None:
  """One line where the run ends before its first update (it would collect only)."""
  if total_frames(cfg) >= first_update_frames(cfg):
    return None
  return (f'the run ends at {total_frames(cfg):,} env frames, before the replay can feed its '
          f'first update (at {first_update_frames(cfg):,}): it collects and trains nothing; '
          'raise run.steps')


def steps_note(cfg) -> str | None:
  """One line where run.steps is not a whole number of calls, naming the frames trained."""
  if total_frames(cfg) == cfg.run.steps:
    return None
  return (f'run.steps = {cfg.run.steps:,} is not a whole number of calls of '
          f'{call_iterations(cfg)} iterations x {frames_per_iteration(cfg)} frames: the run '
          f'trains {total_frames(cfg):,} env frames')


def call_note(cfg) -> str | None:
  """One line where a metric line's iterations split into calls of a quarter of
  impl.call_iterations or less (its iteration count has no divisor near it): each call costs
  the host a launch and a sync, so such a run is slower per frame."""
  n, k, most = log_iterations(cfg), call_iterations(cfg), cfg.impl.call_iterations
  if 4 * k > min(n, most):
    return None
  return (f'a metric line of {n} iterations (run.log_every / (train.num_envs x '
          f'env.action_repeat)) runs in calls of only {k} iterations (impl.call_iterations = '
          f'{most}): a run.log_every whose iteration count has a divisor near {most} is faster')


def run_facts(cfg, logdir: str, resume: bool, seeds) -> dict:
  """The run's fixed facts: the replay's capacity per env (train.replay_capacity, or the run's
  length where that is less) and the seed count. On a resume, those the run wrote to
  run_state.json, so that the state has the shape its checkpoints hold; where the resumed run
  is longer than the replay holds, the capacity it grows to after the restore, with
  'restored_capacity_per_env' the checkpoint's (a replay never shrinks: its data stay)."""
  needed = loop.replay_capacity(cfg, total_iterations(cfg) * cfg.train.num_envs)
  path = os.path.join(logdir, 'run_state.json')
  if not (resume and os.path.exists(path)):
    return {'replay_capacity_per_env': needed, 'seeds': seeds or 1}
  with open(path) as f:
    saved = json.load(f)
  saved.setdefault('seeds', 1)
  if seeds is not None and seeds != saved['seeds']:
    raise UsageError(f'--seeds {seeds}: the run in {logdir} was started with '
                     f'--seeds {saved["seeds"]}')
  held = saved['replay_capacity_per_env']
  if needed > held:
    return dict(saved, replay_capacity_per_env=needed, restored_capacity_per_env=held)
  return saved


def dry_run(cfg, action_size: int) -> dict:
  """Prints the config's parameter counts per module and one JSON line
  {"config": NAME, "total": N, "modules": {...}}, which it returns."""
  agent = Agent(cfg, action_size)
  counts = agent.param_counts(jax.eval_shape(agent.init_params, jax.random.PRNGKey(0)))
  total = sum(counts.values())
  width = max(len(k) for k in counts)
  print(f'{cfg.name}: {cfg.description}')
  for name, n in counts.items():
    print(f'  {name:<{width}}  {n:>12,}')
  print(f'  {"total":<{width}}  {total:>12,}  (trainable; the slow critic copy is not counted)')
  line = {'config': cfg.name, 'total': total, 'modules': counts}
  print(json.dumps(line))
  return line


def cpu_estimate(cfg, agent, seeds: int = 1) -> tuple[float, str]:
  """(seconds, text): a lower bound on the run's time here, the updates' FLOPs (XLA's cost
  analysis of one update, no compilation) over this CPU's measured float32 matmul rate.
  Environment stepping and the policy come on top; the progress bar's ETA is the measured
  figure."""
  t, e, m = cfg.train, cfg.env, cfg.model
  length, _ = loop.window(cfg)
  # The batch exactly as the loop feeds it: shapes of a replay window gathered from a replay.
  replay = jax.eval_shape(lambda: replay_lib.create(t.num_envs, length, e.image_size,
                                                    agent.action_size, m.deter, m.stoch))
  batch = jax.eval_shape(lambda r, k: replay_lib.gather(
      r, *replay_lib.sample_indices(r, k, t.batch_size, length), m.classes), replay,
      jax.random.PRNGKey(0))
  state = jax.eval_shape(agent.init_state, jax.random.PRNGKey(0))
  cost = jax.jit(agent.update).lower(state, batch, jax.random.PRNGKey(0)).cost_analysis() or {}
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else {}
  flops = float(cost.get('flops', 0.0))
  x = jnp.ones((1024, 1024), jnp.float32)
  mm = jax.jit(lambda a: a @ a)
  mm(x).block_until_ready()
  t0 = time.perf_counter()
  for _ in range(5):
    mm(x).block_until_ready()
  rate = 5 * 2 * 1024 ** 3 / (time.perf_counter() - t0)
  updates = total_iterations(cfg) * loop.updates_per_iteration(cfg) * seeds
  seconds = updates * flops / rate
  span = f'{seconds / 3600:,.1f} h' if seconds >= 3600 else f'{seconds / 60:.1f} min'
  return seconds, (f'{updates:,.0f} updates x {flops / 1e9:,.1f} GFLOP (XLA cost analysis) at '
                   f'this CPU\'s {rate / 1e9:,.0f} GFLOP/s matmul rate: at least {span} of '
                   'updates alone (a lower bound; the progress bar gives the measured ETA)')


def host_memory_available() -> int | None:
  """Bytes of memory the machine has available (Linux MemAvailable), or None where unknown."""
  try:
    with open('/proc/meminfo') as f:
      for line in f:
        if line.startswith('MemAvailable:'):
          return int(line.split()[1]) * 1024
  except OSError:
    pass
  return None


def check_device_memory(cfg, action_size: int, facts: dict, n_dev: int):
  """Prints the device and the replay's size; UsageError before a replay is allocated that
  would not fit the device's memory (on a CPU: the machine's available memory, with room for
  the copy its first update makes)."""
  device = jax.devices()[0]
  seeds, capacity = facts['seeds'], facts['replay_capacity_per_env']
  mem = seeds * replay_lib.nbytes(cfg.train.num_envs, capacity, cfg.env.image_size,
                                  action_size, cfg.model.deter, cfg.model.stoch, jnp.bfloat16)
  print(f'train.py: device {device.device_kind if device.platform != "cpu" else "CPU"}; replay '
        f'{capacity:,} steps x {cfg.train.num_envs} envs'
        + (f' x {seeds} seeds' if seeds > 1 else '') + f' = {mem / 2**30:.2f} GiB', flush=True)
  if n_dev > 1:
    split = 'seeds' if seeds > 1 else 'environments and batch'
    print(f'train.py: data-parallel over {n_dev} devices ({split} split); replay per device '
          f'{mem / n_dev / 2**30:.2f} GiB', flush=True)
    mem /= n_dev
  if device.platform == 'cpu':
    limit, need = host_memory_available(), 2 * mem
  else:
    limit, need = (device.memory_stats() or {}).get('bytes_limit'), mem / 0.8
  if limit and need > limit:
    raise UsageError(f'the replay needs {mem / 2**30:.1f} GiB but the '
                     f'{"machine has" if device.platform == "cpu" else "device has"} '
                     f'{limit / 2**30:.1f} GiB available: lower train.replay_capacity, '
                     'train.num_envs, run.steps or --seeds')


def check_cpu_time(cfg, agent, seeds: int, allow_cpu: bool):
  """On a CPU-only machine: says so; UsageError where the lower bound on the updates' time
  (`cpu_estimate`) passes an hour and `allow_cpu` is not set."""
  if jax.devices()[0].platform != 'cpu':
    return
  seconds, text = cpu_estimate(cfg, agent, seeds)
  if seconds > 3600 and not allow_cpu:
    raise UsageError(f'no GPU found, and on this CPU the run takes {text}. Pass --allow-cpu to '
                     'train here anyway, or run it on a GPU')
  print('train.py: no GPU found, training on the CPU (the progress line gives the measured '
        'ETA)', flush=True)
