"""Train KAN-Dreamer on DMC walker_walk from pixels.

  python train.py                                  # the paper's baseline
  python train.py --config fkan_pred --seed 1      # a variant (configs/*.toml)
  python train.py --config smoke --set train.batch_size=8 --logdir runs/smoke
  python train.py --logdir runs/smoke --resume     # continue a run with its own config
  python train.py --config kan_ac --dry-run        # build, print parameter counts, exit

--dry-run ends with one JSON line {"config": NAME, "total": N, "modules": {...}}.
Exit status: 0 trained (or the run was already complete), 2 a bad argument, config or logdir
(one line names it; nothing is changed), 3 a non-finite loss or gradient, 130 / 143 stopped
by SIGINT / SIGTERM. A first signal stops the run after the jitted call in flight and saves a
checkpoint; a second one quits at once, keeping the last checkpoint.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import signal
import sys
import time


class UsageError(Exception):
  """A bad argument, config or logdir: main prints it in one line and exits 2."""


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--config', default=None,
                 help='configs/NAME.toml or a path to a .toml (default: baseline; with --resume '
                      "the run's own config.json)")
  p.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                 help='dotted override, e.g. train.batch_size=32 (repeatable)')
  p.add_argument('--logdir', default=None, help='default: runs/CONFIG-seedSEED')
  p.add_argument('--steps', type=int, default=None, help='env frames (overrides run.steps)')
  p.add_argument('--seed', type=int, default=None, help='overrides run.seed')
  p.add_argument('--resume', action='store_true', help='continue the run in --logdir')
  p.add_argument('--seeds', type=int, default=None, metavar='K',
                 help='train K independent agents (seeds run.seed .. run.seed + K - 1) in one '
                      'program; each logs to LOGDIR/seedN')
  p.add_argument('--compile-cache', default=None, metavar='DIR',
                 help="JAX's persistent compilation cache, shared by the runs of a machine "
                      '(default: $JAX_COMPILATION_CACHE_DIR, else ~/.cache/mjx-kandreamer/xla; '
                      '"none": off)')
  p.add_argument('--allow-cpu', action='store_true',
                 help='train on a CPU-only machine even when the estimate runs to hours')
  p.add_argument('--dry-run', action='store_true', help='build the agent, print parameter counts')
  return p.parse_args(argv)


# ---------------------------------------------------------------------- stopping

class Stop:
  """SIGINT / SIGTERM: the first asks the run to stop after the jitted call in flight (the
  loop checks `signum` between calls); a second quits at once, keeping the last checkpoint."""

  def __init__(self):
    self.signum = None
    self.waiting = False            # in `wait`, which reports the stop itself
    self._old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

  @property
  def status(self) -> int:
    return 130 if self.signum == signal.SIGINT else 143

  def _on_signal(self, signum, frame):
    del frame
    if self.signum is not None:
      quit_now(self.status, f'signal {signum} again: quitting now; the last checkpoint is kept')
    self.signum = signum
    if not self.waiting:
      print(f'\ntrain.py: signal {signum}: stopping after the current call (again to quit at '
            'once)', file=sys.stderr, flush=True)

  def wait(self, future, what: str, on_stop):
    """future.result(), checking for a signal every 0.1 s; on one, `on_stop(what)` (which
    quits)."""
    self.waiting = True
    try:
      while True:
        if self.signum is not None:
          on_stop(what)
        try:
          return future.result(timeout=0.1)
        except concurrent.futures.TimeoutError:
          pass
    finally:
      self.waiting = False

  def restore(self):
    for s, handler in self._old.items():
      signal.signal(s, handler)


def quit_now(status: int, message: str):
  """Ends the process at once with `status` after one line on stderr: no interpreter teardown,
  which would wait for (or crash in) a compilation still running in a background thread."""
  print(f'\ntrain.py: {message}', file=sys.stderr, flush=True)
  sys.stdout.flush()
  os._exit(status)


# ---------------------------------------------------------------------- config and logdir

def make_env(cfg):
  import envs
  e, i = cfg.env, cfg.impl
  return envs.make(e.task, action_repeat=e.action_repeat, image_size=e.image_size,
                   camera=e.camera, shadows=e.shadows, reflection=e.reflection,
                   solver_iterations=i.solver_iterations, ls_iterations=i.ls_iterations,
                   matmul_precision=i.physics_precision, render_backend=i.render_backend)


def configure_compile_cache(choice):
  """Points JAX's persistent compilation cache at `choice` ("none": off; None: the
  environment's JAX_COMPILATION_CACHE_DIR, else ~/.cache/mjx-kandreamer/xla), so that a run
  after the first on a machine loads its programs instead of compiling them."""
  import jax
  if choice == 'none':
    jax.config.update('jax_enable_compilation_cache', False)
    return
  path = choice or os.environ.get('JAX_COMPILATION_CACHE_DIR') or os.path.join(
      os.path.expanduser('~'), '.cache', 'mjx-kandreamer', 'xla')
  jax.config.update('jax_enable_compilation_cache', True)
  jax.config.update('jax_compilation_cache_dir', path)


def load_config(args):
  """The run's config: --config (default baseline) with the overrides; with --resume the
  config.json the run wrote, with the overrides (a --config that gives another is an error
  naming both)."""
  from mjx_kandreamer import config
  overrides = list(args.overrides)
  if args.steps is not None:
    overrides.append(f'run.steps={args.steps}')
  if args.seed is not None:
    overrides.append(f'run.seed={args.seed}')
  if not (args.resume and args.logdir):
    return config.load(args.config or 'baseline', overrides)
  path = os.path.join(args.logdir, 'config.json')
  if not os.path.isfile(path):
    raise UsageError(f'--resume: no config.json in {args.logdir}')
  cfg = config.load_run(path, overrides)
  if args.config is not None:
    given = config.load(args.config, overrides)
    diff = config.differences(given, cfg)
    if diff:
      raise UsageError(f'--resume: --config {args.config} differs from the run\'s own config '
                       f'({cfg.name}, {path}) in {", ".join(diff[:6])}'
                       + (f' and {len(diff) - 6} more' if len(diff) > 6 else '')
                       + '; leave out --config to continue the run as it was')
  return cfg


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


def prepare_logdir(path: str):
  """Creates the logdir and proves it writable, before anything is compiled."""
  try:
    os.makedirs(path, exist_ok=True)
    probe = os.path.join(path, '.write-test')
    with open(probe, 'w') as f:
      f.write('ok')
    os.remove(probe)
  except OSError as e:
    raise UsageError(f'--logdir {path} is not writable: {e}') from None


def run_facts(cfg, logdir: str, resume: bool, seeds) -> dict:
  """The run's fixed facts (replay capacity per env, seed count): fresh, or on --resume those
  the run wrote to run_state.json, so a resumed run keeps the buffer and state shape its
  checkpoints hold."""
  from mjx_kandreamer import loop
  path = os.path.join(logdir, 'run_state.json')
  if resume and os.path.exists(path):
    with open(path) as f:
      saved = json.load(f)
    saved.setdefault('seeds', 1)
    if seeds is not None and seeds != saved['seeds']:
      raise UsageError(f'--seeds {seeds}: the run in {logdir} was started with '
                       f'--seeds {saved["seeds"]}')
    return saved
  total_agent_steps = total_iterations(cfg) * cfg.train.num_envs
  return {'replay_capacity_per_env': loop.replay_capacity(cfg, total_agent_steps),
          'seeds': seeds or 1}


def total_iterations(cfg) -> int:
  return -(-cfg.run.steps // (cfg.train.num_envs * cfg.env.action_repeat))


# ---------------------------------------------------------------------- before training

def dry_run(cfg) -> dict:
  import jax
  from mjx_kandreamer.agent import Agent
  env = make_env(cfg)
  agent = Agent(cfg, env.action_size)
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
  import jax
  import jax.numpy as jnp
  from mjx_kandreamer import loop, replay as replay_lib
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


def check_device_memory(cfg, env, facts: dict, n_dev: int):
  """Prints the device and the replay's size; UsageError before a replay is allocated that
  would not fit the device's memory (on a CPU: the machine's available memory, with room for
  the copy its first update makes)."""
  import jax
  from mjx_kandreamer import replay
  device = jax.devices()[0]
  seeds, capacity = facts['seeds'], facts['replay_capacity_per_env']
  mem = seeds * replay.nbytes(cfg.train.num_envs, capacity, cfg.env.image_size,
                              env.action_size, cfg.model.deter, cfg.model.stoch,
                              jax.numpy.bfloat16)
  print(f'device: {device.device_kind if device.platform != "cpu" else "CPU"}; replay '
        f'{capacity:,} steps x {cfg.train.num_envs} envs'
        + (f' x {seeds} seeds' if seeds > 1 else '') + f' = {mem / 2**30:.2f} GiB', flush=True)
  if n_dev > 1:
    split = 'seeds' if seeds > 1 else 'environments and batch'
    print(f'data-parallel over {n_dev} devices ({split} split); replay per device '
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
  """On a CPU-only machine: prints the estimate; UsageError where it runs to hours and
  --allow-cpu was not given."""
  import jax
  if jax.devices()[0].platform != 'cpu':
    return
  seconds, text = cpu_estimate(cfg, agent, seeds)
  if seconds > 3600 and not allow_cpu:
    raise UsageError(f'no GPU found, and on this CPU the run takes {text}. Pass --allow-cpu to '
                     'train here anyway, or run it on a GPU')
  print(f'train.py: no GPU found, training on the CPU. Estimate: {text}.', flush=True)


# ---------------------------------------------------------------------- the run

class Seeds:
  """How one program runs K independent seeds: with K > 1 the functions are vmapped over a
  leading seed axis of the state, the keys and the results; with K = 1 they run as written
  (the program the benchmarks measure)."""

  def __init__(self, ids):
    import jax
    self.ids, self.n = list(ids), len(ids)
    many = self.n > 1
    self.batched = jax.vmap if many else (lambda f: f)
    self.fold_in = jax.vmap(jax.random.fold_in, (0, None)) if many else jax.random.fold_in
    keys = jax.vmap(lambda s: jax.random.split(jax.random.PRNGKey(s)))(jax.numpy.array(self.ids))
    self.k_init, self.k_eval = (keys[:, 0], keys[:, 1]) if many else (keys[0, 0], keys[0, 1])

  def split(self, x) -> list:
    """A result with the seed axis (or a single seed's) as one numpy value per seed."""
    import numpy as np
    return list(np.asarray(x)) if self.n > 1 else [np.asarray(x)]

  def first(self, tree):
    import jax
    return jax.tree_util.tree_map(lambda x: x[0], tree) if self.n > 1 else tree

  def sums(self, sums: dict) -> list:
    return [{k: v[i] for k, v in sums.items()} for i in range(self.n)] if self.n > 1 else [sums]


class Placement:
  """Where the state lives: one device (every field None), or sharded over a mesh of all of
  them (parallel.py): the state's shardings, the batch constraint and the jit placements."""

  def __init__(self, cfg, seeds: Seeds, init):
    import jax
    from mjx_kandreamer import parallel
    n_dev = jax.device_count()
    try:
      parallel.check_divisible(cfg, n_dev, seeds.n)
    except ValueError as e:
      raise UsageError(str(e)) from None
    self.mesh = parallel.make_mesh() if n_dev > 1 else None
    self.shardings = self.constrain = None
    self.train_jit, self.update_jit = {}, {}
    if self.mesh is not None:
      self.shardings = parallel.state_shardings(jax.eval_shape(init, seeds.k_init), self.mesh,
                                                cfg.train.num_envs, seeds.n)
      self.constrain = parallel.batch_constraint(self.mesh) if seeds.n == 1 else None
      # The state keeps its sharding across calls; the metric sums come back whole.
      out = (self.shardings, parallel.replicated(self.mesh))
      self.train_jit = dict(in_shardings=(self.shardings,), out_shardings=out)
      self.update_jit = dict(in_shardings=out, out_shardings=out)

  def init(self, init, key):
    import jax
    if self.mesh is None:
      return jax.jit(init)(key)
    return jax.jit(init, out_shardings=self.shardings)(key)

  def put(self, state):
    import jax
    return state if self.mesh is None else jax.device_put(state, self.shardings)


def restore(ckpt, state, logdir: str, placement: Placement, log_paths):
  """(state, host counters) of the newest readable checkpoint. The metric lines past it are
  dropped, so that the resumed run writes none twice."""
  from mjx_kandreamer import checkpoint, logger
  try:
    restored = ckpt.restore(state)
  except checkpoint.StateMismatch as e:
    raise UsageError(f'--resume: {e}') from None
  if restored is None:
    raise UsageError(f'--resume: no readable checkpoint in {logdir}')
  state, host, step = restored
  dropped = sum(logger.drop_after(p, step) for p in log_paths)
  print(f'resumed from checkpoint at {step:,} env frames'
        + (f' ({dropped} metric lines past it dropped)' if dropped else ''), flush=True)
  return placement.put(state), host


def largest_divisor(n: int, at_most: int) -> int:
  return max(d for d in range(1, min(n, at_most) + 1) if n % d == 0)


def merge_sums(a: dict | None, b: dict) -> dict:
  """Metric sums of two calls (host numpy values, any leading seed axis): added, the return
  maximum maxed."""
  import numpy as np
  if a is None:
    return b
  return {k: (np.maximum(a[k], b[k]) if k == 'episode_return_max' else a[k] + b[k]) for k in b}


class Programs:
  """The run's jitted programs: the training call (`chunk` loop iterations, compiled in the
  background so that a signal can stop the run while it compiles), the host-driven update
  (impl.fuse_updates = false), evaluation and the open-loop video."""

  def __init__(self, cfg, agent, env, seeds: Seeds, placement: Placement, chunk: int, state):
    import jax
    from mjx_kandreamer import loop
    b = seeds.batched
    self.cfg, self.chunk, self.fused = cfg, chunk, cfg.impl.fuse_updates
    train_step = jax.jit(b(loop.make_train_step(agent, env, cfg, chunk, self.fused,
                                                placement.constrain)),
                         donate_argnums=0, **placement.train_jit)
    self._compiling = _compile_in_background(train_step, state)
    self.train_step = None
    self.update_step = (None if self.fused else jax.jit(
        b(loop.make_update_step(agent, cfg, placement.constrain)), donate_argnums=0,
        **placement.update_jit))
    self.evaluate = (jax.jit(b(loop.make_evaluate(agent, env, cfg.run.eval_episodes,
                                                  record_video=True)))
                     if cfg.run.eval_every else None)
    self.openloop = jax.jit(b(loop.make_openloop(agent, cfg))) if cfg.run.video_every else None
    if placement.mesh is None:
      # Compile the evaluation programs while the first training calls run, instead of
      # stalling the run at the first evaluation.
      key = seeds.fold_in(seeds.k_eval, 0)
      if self.evaluate is not None:
        self.evaluate = _run_compiled(self.evaluate, _compile_in_background(
            self.evaluate, state.agent.params, key))
      if self.openloop is not None:
        self.openloop = _run_compiled(self.openloop, _compile_in_background(
            self.openloop, state.agent.params, state.replay, key))

  def compiled(self, stop: Stop, on_stop):
    """Waits for the training call's compilation, checking for a signal."""
    if self.train_step is None:
      self.train_step = stop.wait(self._compiling, 'compiling', on_stop)

  def call(self, state, iterations: int, stop: Stop):
    """`iterations` loop iterations as calls of `chunk` (and with host-driven updates the
    updates they made due); stops early at a signal. Returns (state, host metric sums,
    iterations done). With fused updates the next call is dispatched before the previous
    one's sums are read, so the device never waits for the host between calls."""
    from mjx_kandreamer import loop
    sums, done, queued = None, 0, []
    while True:
      state, chunk_sums = self.train_step(state)
      if not self.fused:
        for _ in range(loop.due_updates(state, self.cfg)):
          state, chunk_sums = self.update_step(state, chunk_sums)
      queued.append(chunk_sums)
      done += self.chunk
      if len(queued) > (1 if self.fused else 0):
        sums = merge_sums(sums, _fetch(queued.pop(0)))
      if done >= iterations or stop.signum is not None:
        break
    for chunk_sums in queued:
      sums = merge_sums(sums, _fetch(chunk_sums))
    return state, sums, done


def _fetch(tree):
  """The host values of a call's results, polling for them so that a signal is noted
  meanwhile (a blocking read would hold the handler until the call ends)."""
  import jax
  while not all(x.is_ready() for x in jax.tree_util.tree_leaves(tree)):
    time.sleep(0.01)
  return jax.device_get(tree)


def _compile_in_background(jitted, *example_args):
  """A future of `jitted` compiled ahead of time for arguments shaped like `example_args`, in
  a background thread (XLA releases the GIL while it compiles)."""
  import jax
  specs = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(
      x, 'sharding', None)), example_args)
  pool = concurrent.futures.ThreadPoolExecutor(1)
  future = pool.submit(lambda: jitted.lower(*specs).compile())
  pool.shutdown(wait=False)
  return future


def _run_compiled(jitted, future):
  """A callable that runs the compiled program of `future`, or `jitted` where that compile
  failed (the plain jit path then reports the error)."""
  def call(*args):
    try:
      compiled = future.result()
    except Exception:                     # noqa: BLE001
      return jitted(*args)
    return compiled(*args)
  return call


def write_videos(logdir: str, frames: int, eval_frames, true, model):
  """videos/eval_FRAMES.gif (env 0's eval episode) and videos/openloop_FRAMES.gif. A failed
  write warns and training goes on: a video is never worth the run."""
  from mjx_kandreamer import video
  path = os.path.join(logdir, 'videos')
  try:
    os.makedirs(path, exist_ok=True)
    video.write_gif(os.path.join(path, f'eval_{frames:09d}.gif'), eval_frames)
    video.write_gif(os.path.join(path, f'openloop_{frames:09d}.gif'),
                    video.openloop_grid(true, model), fps=10)
  except OSError as e:
    print(f'\ntrain.py: warning: could not write the videos in {path}: {e}', file=sys.stderr)


def _seed_metrics(cfg, sums: dict, dt: float, fps: float, wall_s: float, counts: dict,
                  peak_bytes) -> dict:
  """One seed's metric line from its sums over one call (None where nothing was measured)."""
  from mjx_kandreamer import loop
  n_up = int(sums['updates'])
  metrics = {k: float(sums[k]) / n_up for k in loop.METRIC_KEYS} if n_up else {}
  episodes = int(sums['episodes'])
  metrics.update({
      'train/episodes': episodes,
      'train/return': float(sums['episode_return_sum']) / episodes if episodes else None,
      'train/return_max': float(sums['episode_return_max']) if episodes else None,
      'perf/fps_policy': fps,
      'perf/fps_train': n_up * cfg.train.batch_size * cfg.train.batch_length / dt,
      'perf/updates_per_s': n_up / dt, 'perf/updates': n_up, 'perf/wall_s': wall_s,
      'params/total': sum(counts.values()), **{f'params/{k}': v for k, v in counts.items()},
  })
  if peak_bytes is not None:
    metrics['perf/device_peak_gib'] = peak_bytes / 2**30
  return metrics


def _write_logs(logs, frames: int, rows: list, evaluated, fps: float):
  """Each seed's metric line (with the eval return where one ran) and videos; the progress
  bar with the seeds' mean training and eval returns."""
  for i, (log, metrics) in enumerate(zip(logs, rows)):
    if evaluated is not None:
      metrics['eval/return'] = float(evaluated[0][i].mean())
    log.write(frames, metrics)
    if evaluated is not None and evaluated[1] is not None:
      write_videos(log.logdir, frames, *evaluated[1][i])
  mean = lambda key: _mean([m.get(key) for m in rows])
  logs[0].progress(frames, mean('train/return'), mean('eval/return'), fps)


def _mean(values):
  known = [v for v in values if v is not None]
  return sum(known) / len(known) if known else None


def _evaluate(programs: Programs, state, seeds: Seeds, host: dict, cfg):
  """(per-seed eval returns, per-seed video triples or None) of one evaluation."""
  k = seeds.fold_in(seeds.k_eval, host['evals'])
  returns, frames = programs.evaluate(state.agent.params, k)
  host['evals'] += 1
  videos = None
  if programs.openloop is not None and host['evals'] % cfg.run.video_every == 0:
    true, model = programs.openloop(state.agent.params, state.replay, seeds.fold_in(k, 1))
    videos = list(zip(seeds.split(frames), seeds.split(true), seeds.split(model)))
  return seeds.split(returns), videos


def _nonfinite_seeds(state, seeds: Seeds) -> list:
  return [s for s, flag in zip(seeds.ids, seeds.split(state.nonfinite)) if flag]




# ---------------------------------------------------------------------- training


def train(cfg, env, agent, logdir: str, resume: bool, facts: dict, stop: Stop) -> int:
  """Trains facts['seeds'] independent agents (seeds run.seed, run.seed + 1, ...) in one
  program: with several, the state gets a leading seed axis (vmap) and each seed logs to
  seedN/. Returns the exit status (train.py's docstring)."""
  from mjx_kandreamer import checkpoint, config, logger, loop
  frames_per_iter = cfg.train.num_envs * cfg.env.action_repeat
  total_iters = total_iterations(cfg)
  iters_per_log = max(1, cfg.run.log_every // frames_per_iter)
  run_seeds = Seeds([cfg.run.seed + i for i in range(facts['seeds'])])
  init = run_seeds.batched(lambda k: loop.init_state(agent, env, cfg,
                                                     facts['replay_capacity_per_env'], k))
  placement = Placement(cfg, run_seeds, init)
  ckpt = checkpoint.Checkpointer(os.path.join(logdir, 'checkpoints'), cfg.run.keep_checkpoints)
  if not resume:
    with open(os.path.join(logdir, 'run_state.json'), 'w') as f:
      json.dump(facts, f)

  def on_stop(what):
    kept = ckpt.steps()
    if not kept and not resume:          # nothing was trained: the logdir holds no run
      os.remove(os.path.join(logdir, 'run_state.json'))
    quit_now(stop.status, f'signal {stop.signum} while {what}: nothing new saved; '
             + (f'the last checkpoint ({kept[-1]:,} env frames) is kept' if kept
                else 'no checkpoint yet'))

  pool = concurrent.futures.ThreadPoolExecutor(1)    # initialised aside, so a signal is heard
  state = stop.wait(pool.submit(placement.init, init, run_seeds.k_init), 'initialising', on_stop)
  pool.shutdown(wait=False)
  log_dirs = ([logdir] if run_seeds.n == 1 else
              [os.path.join(logdir, f'seed{s}') for s in run_seeds.ids])
  host = {'iterations': 0, 'evals': 0, 'wall_s': 0.0}
  if resume:
    state, host = restore(ckpt, state, logdir, placement,
                          [os.path.join(d, 'metrics.jsonl') for d in log_dirs])
  # Written once the state is known to fit: a resume that fails leaves the run's config as it was.
  with open(os.path.join(logdir, 'config.json'), 'w') as f:
    f.write(config.to_json(cfg))
  counts = agent.param_counts(run_seeds.first(state.agent.params))
  programs = Programs(cfg, agent, env, run_seeds, placement,
                      largest_divisor(iters_per_log, cfg.impl.call_iterations), state)
  logs = [logger.Logger(d, cfg.run.steps, seed=s) for d, s in zip(log_dirs, run_seeds.ids)]

  status = 0
  try:
    programs.compiled(stop, on_stop)
    while host['iterations'] < total_iters and status == 0:
      state, status = _one_log_interval(cfg, programs, state, host, run_seeds, logs, ckpt,
                                        counts, stop, iters_per_log)
  finally:
    for log in logs:
      log.close()
    ckpt.close()
  if status == 0:
    _report_done(cfg, logdir, host, logs[0])
  return status


def _one_log_interval(cfg, programs, state, host, run_seeds, logs, ckpt, counts, stop,
                      iters_per_log):
  """Trains up to one metric line's iterations, then logs, evaluates and checkpoints as due.
  Returns (state, the exit status so far: 0 to go on)."""
  import jax
  frames_per_iter = cfg.train.num_envs * cfg.env.action_repeat
  t0 = time.time()
  state, sums, done = programs.call(state, iters_per_log, stop)
  dt = time.time() - t0
  bad = _nonfinite_seeds(state, run_seeds)
  if bad:
    print(f'\ntrain.py: a non-finite loss or gradient (seed {", ".join(map(str, bad))}) at '
          f'about {(host["iterations"] + done) * frames_per_iter:,} env frames; stopping. The '
          f'last good checkpoint is kept ({ckpt.steps()[-1:] or "none yet"}).', file=sys.stderr)
    return state, 3
  host['iterations'] += done
  host['wall_s'] += dt
  frames = host['iterations'] * frames_per_iter
  last = host['iterations'] >= total_iterations(cfg)
  due = lambda every: every and frames // every > (frames - done * frames_per_iter) // every
  fps = done * frames_per_iter / dt
  peak = (jax.devices()[0].memory_stats() or {}).get('peak_bytes_in_use')
  evaluated = (_evaluate(programs, state, run_seeds, host, cfg)
               if programs.evaluate is not None and stop.signum is None
               and (due(cfg.run.eval_every) or last) else None)
  rows = [_seed_metrics(cfg, seed_sums, dt, fps, host['wall_s'], counts, peak)
          for seed_sums in run_seeds.sums(sums)]
  _write_logs(logs, frames, rows, evaluated, fps)
  if due(cfg.run.checkpoint_every) or last or stop.signum is not None:
    ckpt.save(frames, state, host)
  if stop.signum is not None:
    print(f'\ntrain.py: signal {stop.signum}: checkpoint saved at {frames:,} env frames',
          file=sys.stderr)
    return state, stop.status
  return state, 0


def _report_done(cfg, logdir: str, host: dict, log):
  frames = host['iterations'] * cfg.train.num_envs * cfg.env.action_repeat
  ret = log.last_eval
  print(f'\ntrain.py: done: {frames:,} env frames in {host["wall_s"] / 60:.1f} min of training'
        + (f'; last eval return {ret:.1f}' if ret is not None else '') + f'; logs in {logdir}',
        flush=True)


def main(argv=None):
  args = parse_args(argv)
  stop = Stop()
  try:
    return _main(args, stop)
  except UsageError as e:
    print(f'train.py: {e}', file=sys.stderr)
    return 2
  finally:
    if stop.signum is None:      # after a stop, a late second signal still quits quietly
      stop.restore()


def _main(args, stop: Stop) -> int:
  from mjx_kandreamer import agent as agent_lib
  from mjx_kandreamer import checkpoint, config
  if args.seeds is not None and args.seeds < 1:
    raise UsageError(f'--seeds {args.seeds}: must be >= 1')
  try:
    cfg = load_config(args)
    agent_lib.check_config(cfg)
  except config.ConfigError as e:
    raise UsageError(f'config error: {e}') from None
  if args.dry_run:
    dry_run(cfg)
    return 0
  logdir = args.logdir or os.path.join('runs', f'{cfg.name}-seed{cfg.run.seed}')
  check_logdir(logdir, args.resume)
  newest = checkpoint_steps(logdir)[-1:]
  if (args.resume and newest[0] >= cfg.run.steps
      and checkpoint.intact(os.path.join(logdir, 'checkpoints', str(newest[0])))):
    print(f'train.py: the run in {logdir} is complete ({newest[0]:,} env frames of run.steps = '
          f'{cfg.run.steps:,}); nothing to do (--steps N continues it)')
    return 0
  import jax
  configure_compile_cache(args.compile_cache)
  env = make_env(cfg)
  agent = agent_lib.Agent(cfg, env.action_size)
  facts = run_facts(cfg, logdir, args.resume, args.seeds)
  check_cpu_time(cfg, agent, facts['seeds'], args.allow_cpu)
  check_device_memory(cfg, env, facts, jax.device_count())
  prepare_logdir(logdir)
  return train(cfg, env, agent, logdir, args.resume, facts, stop)


if __name__ == '__main__':
  sys.exit(main())
