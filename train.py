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
  p.add_argument('--dry-run', action='store_true', help='build the agent, print parameter counts')
  return p.parse_args(argv)


def make_env(cfg):
  import envs
  e = cfg.env
  return envs.make(e.task, action_repeat=e.action_repeat, image_size=e.image_size,
                   camera=e.camera, shadows=e.shadows, reflection=e.reflection,
                   solver_iterations=e.solver_iterations, ls_iterations=e.ls_iterations)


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


def train(cfg, logdir: str, resume: bool) -> int:
  import jax
  import numpy as np
  from mjx_kandreamer import checkpoint, config, logger, loop, replay
  from mjx_kandreamer.agent import Agent

  with open(os.path.join(logdir, 'config.json'), 'w') as f:
    f.write(config.to_json(cfg))
  device = jax.devices()[0]
  frames_per_iter = cfg.train.num_envs * cfg.env.action_repeat
  total_iters = -(-cfg.run.steps // frames_per_iter)
  iters_per_call = max(1, cfg.run.log_every // frames_per_iter)
  env = make_env(cfg)
  agent = Agent(cfg, env.action_size)
  # The replay's size is fixed when a run starts (run_state.json), so a resumed run with more
  # --steps keeps the buffer its checkpoints hold.
  run_state = os.path.join(logdir, 'run_state.json')
  if resume and os.path.exists(run_state):
    with open(run_state) as f:
      capacity = json.load(f)['replay_capacity_per_env']
  else:
    capacity = loop.replay_capacity(cfg, total_iters * cfg.train.num_envs)
    with open(run_state, 'w') as f:
      json.dump({'replay_capacity_per_env': capacity}, f)
  mem = replay.nbytes(cfg.train.num_envs, capacity, cfg.env.image_size, env.action_size,
                      cfg.model.deter, cfg.model.stoch, jax.numpy.bfloat16)
  print(f'device: {device.device_kind if device.platform != "cpu" else "CPU"}; replay '
        f'{capacity:,} steps x {cfg.train.num_envs} envs = {mem / 2**30:.2f} GiB', flush=True)
  limit = (device.memory_stats() or {}).get('bytes_limit')
  if limit and mem > 0.8 * limit:
    raise SystemExit(f'train.py: the replay needs {mem / 2**30:.1f} GiB but the device has '
                     f'{limit / 2**30:.1f} GiB: lower train.replay_capacity or train.num_envs')
  if device.platform == 'cpu':
    print('train.py: no GPU found, training on the CPU (only the smoke config is practical '
          'here; the time estimate follows after the first interval)', flush=True)

  key = jax.random.PRNGKey(cfg.run.seed)
  k_init, k_eval = jax.random.split(key)
  state = jax.jit(lambda k: loop.init_state(agent, env, cfg, capacity, k))(k_init)
  ckpt = checkpoint.Checkpointer(os.path.join(logdir, 'checkpoints'), cfg.run.keep_checkpoints)
  host = {'iterations': 0, 'evals': 0, 'wall_s': 0.0}
  if resume:
    restored = ckpt.restore(state)
    if restored is None:
      raise SystemExit(f'train.py: --resume: no readable checkpoint in {logdir}')
    state, host, step = restored
    print(f'resumed from checkpoint at {step:,} env frames', flush=True)
  counts = agent.param_counts(state.agent.params)
  fused = cfg.train.fuse_updates
  train_step = jax.jit(loop.make_train_step(agent, env, cfg, iters_per_call, fused),
                       donate_argnums=0)
  update_step = None if fused else jax.jit(loop.make_update_step(agent, cfg), donate_argnums=0)
  evaluate = (jax.jit(loop.make_evaluate(agent, env, cfg.run.eval_episodes, record_video=True))
              if cfg.run.eval_every else None)
  openloop = jax.jit(loop.make_openloop(agent, cfg)) if cfg.run.video_every else None
  log = logger.Logger(logdir, cfg.run.steps)

  stop = {'signal': None}
  def on_signal(signum, frame):
    stop['signal'] = signum
  old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

  def save():
    frames = host['iterations'] * frames_per_iter
    ckpt.save(frames, state, host)

  status = 0
  try:
    while host['iterations'] < total_iters:
      t0 = time.time()
      state, sums = train_step(state)
      if not fused:
        for _ in range(loop.due_updates(state, cfg)):
          state, sums = update_step(state, sums)
      sums = jax.device_get(sums)
      dt = time.time() - t0
      if bool(state.nonfinite):
        print(f'\ntrain.py: a non-finite loss or gradient at about '
              f'{(host["iterations"] + iters_per_call) * frames_per_iter:,} env frames; stopping. '
              f'The last good checkpoint is kept ({ckpt.steps()[-1:] or "none yet"}).',
              file=sys.stderr)
        status = 3
        break
      host['iterations'] += iters_per_call
      host['wall_s'] += dt
      frames = host['iterations'] * frames_per_iter
      n_up = int(sums['updates'])
      metrics = {k: float(sums[k]) / n_up for k in loop.METRIC_KEYS} if n_up else {}
      episodes = int(sums['episodes'])
      ret = float(sums['episode_return_sum']) / episodes if episodes else None
      fps = iters_per_call * frames_per_iter / dt
      metrics.update({
          'train/episodes': episodes, 'train/return': ret,
          'train/return_max': float(sums['episode_return_max']) if episodes else None,
          'perf/fps_policy': fps,
          'perf/fps_train': n_up * cfg.train.batch_size * cfg.train.batch_length / dt,
          'perf/updates_per_s': n_up / dt, 'perf/updates': n_up, 'perf/wall_s': host['wall_s'],
          'params/total': sum(counts.values()),
          **{f'params/{k}': v for k, v in counts.items()},
      })
      stats = jax.devices()[0].memory_stats() or {}
      if 'peak_bytes_in_use' in stats:
        metrics['perf/device_peak_gib'] = stats['peak_bytes_in_use'] / 2**30
      due = lambda every: every and frames // every > (frames - iters_per_call * frames_per_iter) // every
      if evaluate is not None and (due(cfg.run.eval_every) or host['iterations'] >= total_iters):
        k = jax.random.fold_in(k_eval, host['evals'])
        returns, frames_eval = evaluate(state.agent.params, k)
        host['evals'] += 1
        metrics['eval/return'] = float(np.mean(np.asarray(returns)))
        if openloop is not None and host['evals'] % cfg.run.video_every == 0:
          true, model = openloop(state.agent.params, state.replay, jax.random.fold_in(k, 1))
          write_videos(logdir, frames, np.asarray(frames_eval), np.asarray(true), np.asarray(model))
      log.write(frames, metrics)
      log.progress(frames, ret, fps)
      if due(cfg.run.checkpoint_every) or host['iterations'] >= total_iters or stop['signal']:
        save()
      if stop['signal']:
        print(f'\ntrain.py: signal {stop["signal"]}: checkpoint saved at {frames:,} env frames',
              file=sys.stderr)
        status = 130 if stop['signal'] == signal.SIGINT else 143
        break
  finally:
    for s, h in old.items():
      signal.signal(s, h)
    log.close()
    ckpt.close()
  return status


def main(argv=None):
  args = parse_args(argv)
  from mjx_kandreamer import config
  overrides = list(args.overrides)
  if args.steps is not None:
    overrides.append(f'run.steps={args.steps}')
  if args.seed is not None:
    overrides.append(f'run.seed={args.seed}')
  try:
    cfg = config.load(args.config, overrides)
  except config.ConfigError as e:
    print(f'train.py: config error: {e}', file=sys.stderr)
    return 2
  if args.dry_run:
    dry_run(cfg)
    return 0
  logdir = args.logdir or os.path.join('runs', f'{cfg.name}-seed{cfg.run.seed}')
  _prepare_logdir(logdir, args.resume)
  return train(cfg, logdir, args.resume)


if __name__ == '__main__':
  sys.exit(main())
