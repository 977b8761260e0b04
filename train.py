"""Train KAN-Dreamer on DMC walker_walk from pixels.

  python train.py                                  # the paper's baseline
  python train.py --config fkan_pred --seed 1      # a variant (configs/*.toml)
  python train.py --config smoke --set train.batch_size=8 --logdir runs/smoke
  python train.py --config kan_ac --dry-run        # build, print parameter counts, exit

--dry-run ends with one JSON line {"config": NAME, "total": N, "modules": {...}}.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--config', default='baseline', help='configs/NAME.toml or a path to a .toml')
  p.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                 help='dotted override, e.g. train.batch_size=32 (repeatable)')
  p.add_argument('--logdir', default=None, help='default: runs/CONFIG-seedSEED')
  p.add_argument('--steps', type=int, default=None, help='env frames (overrides run.steps)')
  p.add_argument('--seed', type=int, default=None, help='overrides run.seed')
  p.add_argument('--resume', action='store_true', help='continue the run in --logdir')
  p.add_argument('--seeds', type=int, default=None, metavar='K',
                 help='train K independent agents (seeds run.seed .. run.seed + K - 1) in one '
                      'program; each logs to LOGDIR/seedN')
  p.add_argument('--dry-run', action='store_true', help='build the agent, print parameter counts')
  return p.parse_args(argv)


def make_env(cfg):
  import envs
  e, i = cfg.env, cfg.impl
  return envs.make(e.task, action_repeat=e.action_repeat, image_size=e.image_size,
                   camera=e.camera, shadows=e.shadows, reflection=e.reflection,
                   solver_iterations=i.solver_iterations, ls_iterations=i.ls_iterations,
                   matmul_precision=i.physics_precision, render_backend=i.render_backend)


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


def cpu_estimate(cfg, agent, seeds: int = 1) -> str:
  """A lower bound on the run's time here: the updates' FLOPs (XLA's cost analysis of one
  update, no compilation) over this CPU's measured float32 matmul rate. Environment stepping
  and the policy come on top; the progress bar's ETA is the measured figure."""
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
  iters = -(-cfg.run.steps // (t.num_envs * e.action_repeat))
  updates = iters * loop.updates_per_iteration(cfg) * seeds
  seconds = updates * flops / rate
  span = f'{seconds / 3600:,.1f} h' if seconds >= 3600 else f'{seconds / 60:.1f} min'
  return (f'Estimate: {updates:,.0f} updates x {flops / 1e9:,.1f} GFLOP (XLA cost analysis) at '
          f'this CPU\'s {rate / 1e9:,.0f} GFLOP/s matmul rate: at least {span} of updates '
          'alone (a lower bound; the progress bar gives the measured ETA).')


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


def _compile_in_background(jitted, *example_args):
  """A callable that runs `jitted`, compiled ahead of time in a background thread for
  arguments shaped like `example_args` (XLA releases the GIL while it compiles). A failed
  background compile falls back to compiling at the first call."""
  import concurrent.futures
  import jax
  specs = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), example_args)
  pool = concurrent.futures.ThreadPoolExecutor(1)
  future = pool.submit(lambda: jitted.lower(*specs).compile())
  pool.shutdown(wait=False)

  def call(*args):
    try:
      compiled = future.result()
    except Exception:                     # noqa: BLE001 - the plain jit path reports it
      return jitted(*args)
    return compiled(*args)
  return call


def _prepare_logdir(path: str, resume: bool):
  """Creates the logdir and proves it writable, before anything is compiled."""
  if os.path.exists(path) and not os.path.isdir(path):
    raise SystemExit(f'train.py: --logdir {path} exists and is not a directory')
  has_run = os.path.isdir(os.path.join(path, 'checkpoints')) and os.listdir(os.path.join(path, 'checkpoints'))
  if has_run and not resume:
    raise SystemExit(f'train.py: {path} already holds a run; pass --resume to continue it or '
                     'choose another --logdir')
  if resume and not has_run:
    raise SystemExit(f'train.py: --resume: no checkpoint in {path}')
  try:
    os.makedirs(path, exist_ok=True)
    probe = os.path.join(path, '.write-test')
    with open(probe, 'w') as f:
      f.write('ok')
    os.remove(probe)
  except OSError as e:
    raise SystemExit(f'train.py: --logdir {path} is not writable: {e}') from None


def _run_state(logdir: str, resume: bool, fresh: dict, seeds) -> dict:
  """The run's fixed facts (replay capacity, seed count), written when it starts and read back
  on --resume, so a resumed run keeps the buffer and the state shape its checkpoints hold."""
  path = os.path.join(logdir, 'run_state.json')
  if resume and os.path.exists(path):
    with open(path) as f:
      saved = json.load(f)
    saved.setdefault('seeds', 1)
    if seeds is not None and seeds != saved['seeds']:
      raise SystemExit(f'train.py: --seeds {seeds}: the run in {logdir} was started with '
                       f'--seeds {saved["seeds"]}')
    return saved
  fresh = dict(fresh, seeds=seeds or 1)
  with open(path, 'w') as f:
    json.dump(fresh, f)
  return fresh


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


def _check_replay_memory(cfg, env, capacity: int, seeds: Seeds, n_dev: int):
  """Prints the device and the replay's size; stops before allocating a replay that would not
  fit in the device's memory."""
  import jax
  from mjx_kandreamer import replay
  device = jax.devices()[0]
  mem = seeds.n * replay.nbytes(cfg.train.num_envs, capacity, cfg.env.image_size,
                                env.action_size, cfg.model.deter, cfg.model.stoch,
                                jax.numpy.bfloat16)
  print(f'device: {device.device_kind if device.platform != "cpu" else "CPU"}; replay '
        f'{capacity:,} steps x {cfg.train.num_envs} envs'
        + (f' x {seeds.n} seeds' if seeds.n > 1 else '') + f' = {mem / 2**30:.2f} GiB', flush=True)
  if n_dev > 1:
    split = 'seeds' if seeds.n > 1 else 'environments and batch'
    print(f'data-parallel over {n_dev} devices ({split} split); replay per device '
          f'{mem / n_dev / 2**30:.2f} GiB', flush=True)
    mem /= n_dev
  limit = (device.memory_stats() or {}).get('bytes_limit')
  if limit and mem > 0.8 * limit:
    raise SystemExit(f'train.py: the replay needs {mem / 2**30:.1f} GiB but the device has '
                     f'{limit / 2**30:.1f} GiB: lower train.replay_capacity, train.num_envs '
                     'or --seeds')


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
      raise SystemExit(f'train.py: {e}') from None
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


def _restore(ckpt, state, logdir: str, placement: Placement):
  """(state, host counters) of the newest readable checkpoint, or SystemExit."""
  from mjx_kandreamer import checkpoint
  try:
    restored = ckpt.restore(state)
  except checkpoint.StateMismatch as e:
    raise SystemExit(f'train.py: --resume: {e}') from None
  if restored is None:
    raise SystemExit(f'train.py: --resume: no readable checkpoint in {logdir}')
  state, host, step = restored
  print(f'resumed from checkpoint at {step:,} env frames', flush=True)
  return placement.put(state), host


class Programs:
  """The run's jitted programs: the training call (`iterations` loop iterations), the
  host-driven update (impl.fuse_updates = false), evaluation and the open-loop video."""

  def __init__(self, cfg, agent, env, seeds: Seeds, placement: Placement, iterations: int, state):
    import jax
    from mjx_kandreamer import loop
    b = seeds.batched
    self.fused = cfg.impl.fuse_updates
    self.train_step = jax.jit(b(loop.make_train_step(agent, env, cfg, iterations, self.fused,
                                                     placement.constrain)),
                              donate_argnums=0, **placement.train_jit)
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
        self.evaluate = _compile_in_background(self.evaluate, state.agent.params, key)
      if self.openloop is not None:
        self.openloop = _compile_in_background(self.openloop, state.agent.params, state.replay,
                                               key)

  def call(self, state, cfg):
    """One training call, and with host-driven updates the updates it made due."""
    import jax
    from mjx_kandreamer import loop
    state, sums = self.train_step(state)
    if not self.fused:
      for _ in range(loop.due_updates(state, cfg)):
        state, sums = self.update_step(state, sums)
    return state, jax.device_get(sums)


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
  bar with the seeds' mean training return."""
  for i, (log, metrics) in enumerate(zip(logs, rows)):
    if evaluated is not None:
      metrics['eval/return'] = float(evaluated[0][i].mean())
    log.write(frames, metrics)
    if evaluated is not None and evaluated[1] is not None:
      write_videos(log.logdir, frames, *evaluated[1][i])
  known = [m['train/return'] for m in rows if m['train/return'] is not None]
  logs[0].progress(frames, sum(known) / len(known) if known else None, fps)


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


def _on_signals():
  """Records SIGINT / SIGTERM in the returned dict (the loop stops at its next check) and
  returns (record, restore)."""
  stop = {'signal': None}
  def on_signal(signum, frame):
    stop['signal'] = signum
  old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
  return stop, lambda: [signal.signal(s, h) for s, h in old.items()]


def train(cfg, logdir: str, resume: bool, seeds: int | None = None) -> int:
  """Trains `seeds` independent agents (seeds run.seed, run.seed + 1, ...) in one program:
  with several, the state gets a leading seed axis (vmap) and each seed logs to seedN/.
  Returns the exit status: 0 done, 3 a non-finite update, 130 / 143 stopped by a signal."""
  import jax
  from mjx_kandreamer import checkpoint, config, logger, loop
  from mjx_kandreamer.agent import Agent

  frames_per_iter = cfg.train.num_envs * cfg.env.action_repeat
  total_iters = -(-cfg.run.steps // frames_per_iter)
  iters_per_call = max(1, cfg.run.log_every // frames_per_iter)
  env = make_env(cfg)
  agent = Agent(cfg, env.action_size)
  facts = _run_state(logdir, resume, {'replay_capacity_per_env': loop.replay_capacity(
      cfg, total_iters * cfg.train.num_envs)}, seeds)
  capacity, run_seeds = facts['replay_capacity_per_env'], Seeds(
      [cfg.run.seed + i for i in range(facts['seeds'])])
  init = run_seeds.batched(lambda k: loop.init_state(agent, env, cfg, capacity, k))
  placement = Placement(cfg, run_seeds, init)
  _check_replay_memory(cfg, env, capacity, run_seeds, jax.device_count())
  if jax.devices()[0].platform == 'cpu':
    print('train.py: no GPU found, training on the CPU. ' + cpu_estimate(cfg, agent, run_seeds.n),
          flush=True)
  state = placement.init(init, run_seeds.k_init)
  ckpt = checkpoint.Checkpointer(os.path.join(logdir, 'checkpoints'), cfg.run.keep_checkpoints)
  host = {'iterations': 0, 'evals': 0, 'wall_s': 0.0}
  if resume:
    state, host = _restore(ckpt, state, logdir, placement)
  # Written once the state is known to fit: a resume that fails leaves the run's config as it was.
  with open(os.path.join(logdir, 'config.json'), 'w') as f:
    f.write(config.to_json(cfg))
  counts = agent.param_counts(run_seeds.first(state.agent.params))
  programs = Programs(cfg, agent, env, run_seeds, placement, iters_per_call, state)
  logs = ([logger.Logger(logdir, cfg.run.steps, seed=run_seeds.ids[0])] if run_seeds.n == 1 else
          [logger.Logger(os.path.join(logdir, f'seed{s}'), cfg.run.steps, seed=s)
           for s in run_seeds.ids])
  stop, restore_signals = _on_signals()
  status = 0
  try:
    while host['iterations'] < total_iters:
      t0 = time.time()
      state, sums = programs.call(state, cfg)
      dt = time.time() - t0
      bad = _nonfinite_seeds(state, run_seeds)
      if bad:
        print(f'\ntrain.py: a non-finite loss or gradient (seed {", ".join(map(str, bad))}) at '
              f'about {(host["iterations"] + iters_per_call) * frames_per_iter:,} env frames; '
              f'stopping. The last good checkpoint is kept ({ckpt.steps()[-1:] or "none yet"}).',
              file=sys.stderr)
        status = 3
        break
      host['iterations'] += iters_per_call
      host['wall_s'] += dt
      frames = host['iterations'] * frames_per_iter
      last = host['iterations'] >= total_iters
      due = lambda every: every and frames // every > (frames - iters_per_call * frames_per_iter) // every
      fps = iters_per_call * frames_per_iter / dt
      peak = (jax.devices()[0].memory_stats() or {}).get('peak_bytes_in_use')
      evaluated = (_evaluate(programs, state, run_seeds, host, cfg)
                   if programs.evaluate is not None and (due(cfg.run.eval_every) or last)
                   else None)
      rows = [_seed_metrics(cfg, seed_sums, dt, fps, host['wall_s'], counts, peak)
              for seed_sums in run_seeds.sums(sums)]
      _write_logs(logs, frames, rows, evaluated, fps)
      if due(cfg.run.checkpoint_every) or last or stop['signal']:
        ckpt.save(frames, state, host)
      if stop['signal']:
        print(f'\ntrain.py: signal {stop["signal"]}: checkpoint saved at {frames:,} env frames',
              file=sys.stderr)
        status = 130 if stop['signal'] == signal.SIGINT else 143
        break
  finally:
    restore_signals()
    for log in logs:
      log.close()
    ckpt.close()
  return status


def main(argv=None):
  args = parse_args(argv)
  from mjx_kandreamer import agent, config
  overrides = list(args.overrides)
  if args.steps is not None:
    overrides.append(f'run.steps={args.steps}')
  if args.seed is not None:
    overrides.append(f'run.seed={args.seed}')
  try:
    cfg = config.load(args.config, overrides)
    agent.check_config(cfg)
  except config.ConfigError as e:
    print(f'train.py: config error: {e}', file=sys.stderr)
    return 2
  if args.dry_run:
    dry_run(cfg)
    return 0
  logdir = args.logdir or os.path.join('runs', f'{cfg.name}-seed{cfg.run.seed}')
  if args.seeds is not None and args.seeds < 1:
    print(f'train.py: --seeds {args.seeds}: must be >= 1', file=sys.stderr)
    return 2
  _prepare_logdir(logdir, args.resume)
  return train(cfg, logdir, args.resume, args.seeds)


if __name__ == '__main__':
  sys.exit(main())
