"""The host driver of a run: build, check, compile, train, log, evaluate, checkpoint, resume.

`main(...)` is train.py's whole job after parsing: it loads the config, runs the preflight
checks (preflight.py), builds the environment and agent, and calls `train`, returning the
exit status: 0 trained (or the run was already complete), 2 a bad argument, config or logdir
(one line names it; nothing is changed), 3 a non-finite loss or gradient, 4 stopped at its
time budget (`minutes`: its last line evaluated and checkpointed as a run's end is; --resume
continues it), 130 / 143 stopped by SIGINT / SIGTERM (stopping.py).

`train` runs the fused loop (loop.py) as jitted calls of at most `impl.call_iterations`
iterations. Each metric line (`run.log_every` env frames) is one or more calls; after it the
driver writes the metrics, evaluates, writes videos and checkpoints as due. With
`impl.eval_in_loop` an evaluation due after a line starts in a slot of the state instead
(loop.EvalSlots), runs inside the following calls, and is written in a line of its own when
its episodes end; the last line drains the slots. With K seeds (`--seeds K`) the state has a
leading seed axis (parallel.Seeds) and each seed logs to seedN/.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import sys
import threading
import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

import envs
from mjx_kandreamer import checkpoint, config, logger, loop, nets, preflight, provenance, video
from mjx_kandreamer import probe as probe_lib
from mjx_kandreamer import replay as replay_lib
from mjx_kandreamer.agent import Agent
from mjx_kandreamer.parallel import Placement, Seeds
from mjx_kandreamer.preflight import UsageError
from mjx_kandreamer.stopping import Stop, quit_now


def task_table(cfg) -> str:
  """The [env] table of the config's task (envs.options_table); ConfigError naming env.task
  for an unknown task."""
  try:
    return envs.options_table(cfg.env.task)
  except ValueError as err:
    raise config.ConfigError(f'env.task: {err}') from None


def make_env(cfg):
  """The run's environment: [env], the task's own table ([env.walker], ...) and the env keys
  of [impl]."""
  e, i = cfg.env, cfg.impl
  return envs.make(e.task, action_repeat=e.action_repeat, image_size=e.image_size,
                   **e[task_table(cfg)],
                   solver_iterations=i.solver_iterations, ls_iterations=i.ls_iterations,
                   matmul_precision=i.physics_precision, render_backend=i.render_backend)


# ---------------------------------------------------------------------- programs

class Programs(NamedTuple):
  """The run's programs, ready to call: the training call (`chunk` loop iterations), the
  host-driven update (None with fused updates), evaluation and the open-loop video (None
  where the config turns them off)."""
  train_step: Callable
  update_step: Callable | None
  evaluate: Callable | None
  openloop: Callable | None
  probe: Callable | None       # the KAN edge functions (probe.py); None without KAN heads
  chunk: int
  fused: bool
  eval_start: Callable | None = None   # impl.eval_in_loop: loop.make_eval_start, jitted
  eval_drain: Callable | None = None   # and loop.make_eval_drain


def build_programs(cfg, agent, env, seeds: Seeds, placement: Placement, chunk: int, state,
                   stop: Stop, on_stop) -> Programs:
  """Jits the run's programs and compiles them in background threads, so that a signal stops
  the run while it compiles: waits for the training call; on one device evaluation and the
  open-loop video, the probe and the in-loop evaluation's start and drain compile after it,
  while the first training calls run (their tracing would hold the GIL that the training
  program's tracing needs; the drain's program, first called at the run's last line, is then
  ready there)."""
  b, fused = seeds.batched, cfg.impl.fuse_updates
  train_step = jax.jit(b(loop.make_train_step(agent, env, cfg, chunk, fused,
                                              placement.constrain)),
                       donate_argnums=0, **placement.train_jit)
  compiling = compile_in_background(train_step, state)
  update_step = (None if fused else jax.jit(
      b(loop.make_update_step(agent, cfg, placement.constrain)), donate_argnums=0,
      **placement.update_jit))
  in_loop = state.evaluation is not None
  evaluate = (jax.jit(b(loop.make_evaluate(agent, env, cfg.run.eval_episodes,
                                           record=loop.video_frame)))
              if cfg.run.eval_every and not in_loop else None)
  slots_sharding = None if placement.mesh is None else placement.shardings.evaluation
  eval_start, eval_drain = (eval_programs(cfg, agent, env, seeds, slots_sharding) if in_loop
                            else (None, None))
  openloop = jax.jit(b(loop.make_openloop(agent, cfg))) if cfg.run.video_every else None
  probe = (jax.jit(b(probe_lib.make_probe(cfg)))
           if cfg.run.eval_every and probe_lib.probed(cfg) else None)
  if placement.mesh is None:
    key = seeds.fold_in(seeds.k_eval, 0)
    if evaluate is not None:
      evaluate = _run_compiled(evaluate, compile_in_background(
          evaluate, state.agent.params, key, after=compiling))
    if openloop is not None:
      openloop = _run_compiled(openloop, compile_in_background(
          openloop, state.agent.params, state.replay, key, after=compiling))
    if probe is not None:
      probe = _run_compiled(probe, compile_in_background(
          probe, state.agent.params, state.replay, key, _edges(cfg, seeds, None),
          after=compiling))
    if in_loop:
      eval_start = _run_compiled(eval_start, compile_in_background(
          eval_start, state.evaluation, state.agent.params, np.int32(0), key, after=compiling))
      eval_drain = _run_compiled(eval_drain, compile_in_background(
          eval_drain, state.evaluation, after=compiling))
  print('train.py: compiling the training program (a later run of the same shapes on this '
        'machine loads it from the compilation cache)', flush=True)
  t0 = time.time()
  train_step, cached, lower_s = stop.wait(compiling, 'compiling', on_stop)
  how = 'loaded from the compilation cache' if cached else 'compiled'
  print(f'train.py: training program {how} in {time.time() - t0:.0f} s ({lower_s:.0f} s of it '
        'tracing and lowering)', flush=True)
  return Programs(train_step, update_step, evaluate, openloop, probe, chunk, fused,
                  eval_start, eval_drain)


def eval_programs(cfg, agent, env, seeds: Seeds, shardings=None):
  """impl.eval_in_loop's (eval_start, eval_drain), jitted: loop.make_eval_start (the slot
  index shared by all seeds) and loop.make_eval_drain, each donating the slots. On a mesh
  `shardings` (the state's, of its slots) is theirs on the way out, as the training call
  expects."""
  kept = {} if shardings is None else dict(out_shardings=shardings)
  start = loop.make_eval_start(agent, env, cfg.run.eval_episodes)
  eval_start = jax.jit(jax.vmap(start, in_axes=(0, 0, None, 0)) if seeds.n > 1 else start,
                       donate_argnums=0, **kept)
  eval_drain = jax.jit(seeds.batched(loop.make_eval_drain(agent, env)), donate_argnums=0,
                       **kept)
  return eval_start, eval_drain


_CACHE_EVENTS: list = []          # (thread id, event) of JAX's compilation-cache events


def _note_cache_event(event: str, **_):
  if event.startswith('/jax/compilation_cache/cache_'):
    _CACHE_EVENTS.append((threading.get_ident(), event))


jax.monitoring.register_event_listener(_note_cache_event)


def _compile(jitted, specs):
  """(jitted compiled for `specs`, whether JAX's persistent cache held it: a cache hit and no
  miss in this thread while compiling, the seconds that tracing and lowering to StableHLO
  took before XLA's compile or the cache's load)."""
  me, start, t0 = threading.get_ident(), len(_CACHE_EVENTS), time.perf_counter()
  lowered = jitted.lower(*specs)
  lower_s = time.perf_counter() - t0
  compiled = lowered.compile()
  mine = [e for tid, e in _CACHE_EVENTS[start:] if tid == me]
  return compiled, bool(mine) and all(e.endswith('cache_hits') for e in mine), lower_s


def compile_in_background(jitted, *example_args, after=None):
  """A future of _compile's (`jitted` compiled ahead of time for arguments shaped like
  `example_args`, ...), in a background thread (XLA releases the GIL while it compiles) that
  first waits for the future `after`, where one is given."""
  specs = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(
      x, 'sharding', None)), example_args)
  pool = concurrent.futures.ThreadPoolExecutor(1)

  def work():
    if after is not None:
      after.exception()         # waits for it; a failure there is reported where it is used
    return _compile(jitted, specs)

  future = pool.submit(work)
  pool.shutdown(wait=False)
  return future


def _run_compiled(jitted, future):
  """A callable that runs the compiled program of `future`, or `jitted` where that compile
  failed (the plain jit path then reports the error)."""
  def call(*args):
    try:
      compiled = future.result()[0]
    except Exception:                     # noqa: BLE001
      return jitted(*args)
    return compiled(*args)
  return call


def run_calls(programs: Programs, cfg, state, iterations: int, stop: Stop):
  """`iterations` loop iterations as calls of `programs.chunk` (and with host-driven updates
  the updates they made due); stops early at a signal. Returns (state, host metric sums,
  iterations done). With fused updates the next call is dispatched before the previous one's
  sums are read, so the device never waits for the host between calls."""
  sums, done, queued = None, 0, []
  while True:
    state, chunk_sums = programs.train_step(state)
    if not programs.fused:
      for _ in range(loop.due_updates(state, cfg)):
        state, chunk_sums = programs.update_step(state, chunk_sums)
    queued.append(chunk_sums)
    done += programs.chunk
    if len(queued) > (1 if programs.fused else 0):
      sums = merge_sums(sums, _fetch(queued.pop(0)))
    if done >= iterations or stop.signum is not None:
      break
  for chunk_sums in queued:
    sums = merge_sums(sums, _fetch(chunk_sums))
  return state, sums, done


def _fetch(tree):
  """The host values of a call's results, polling for them so that a signal is noted
  meanwhile (a blocking read would hold the handler until the call ends)."""
  while not all(x.is_ready() for x in jax.tree_util.tree_leaves(tree)):
    time.sleep(0.01)
  return jax.device_get(tree)


def merge_sums(a: dict | None, b: dict) -> dict:
  """Metric sums of two calls (host numpy values, any leading seed axis): added, the return
  maximum maxed."""
  if a is None:
    return b
  return {k: (np.maximum(a[k], b[k]) if k == 'episode_return_max' else a[k] + b[k]) for k in b}


# ---------------------------------------------------------------------- logs and videos

def write_videos(logdir: str, frames: int, eval_frames, true, model):
  """videos/eval_FRAMES.gif (env 0's eval episode) and videos/openloop_FRAMES.gif. A failed
  write warns and training goes on: a video is never worth the run."""
  path = os.path.join(logdir, 'videos')
  try:
    os.makedirs(path, exist_ok=True)
    video.write_gif(os.path.join(path, f'eval_{frames:09d}.gif'), np.asarray(eval_frames))
    video.write_gif(os.path.join(path, f'openloop_{frames:09d}.gif'),
                    video.openloop_grid(np.asarray(true), np.asarray(model)), fps=10)
  except Exception as e:        # noqa: BLE001 (on the writer's thread nothing else would say it)
    print(f'\ntrain.py: warning: could not write the videos in {path}: {e!r}', file=sys.stderr)


class VideoWriter:
  """write_videos on one background thread, in order: a pair's GIF encoding (seconds; Pillow
  lets the GIL go) overlaps the training calls after it. close() waits for those queued."""

  def __init__(self):
    self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix='videos')

  def submit(self, logdir: str, frames: int, eval_frames, true, model):
    self._pool.submit(write_videos, logdir, frames, eval_frames, true, model)

  def close(self):
    self._pool.shutdown(wait=True)


def seed_metrics(run, sums: dict, dt: float, fps: float, wall_s: float, peak_bytes) -> dict:
  """One seed's metric line from its sums over one metric interval (None where nothing was
  measured; the success rate only for a task with a success criterion)."""
  cfg = run.cfg
  n_up = int(sums['updates'])
  metrics = {k: float(sums[k]) / n_up for k in loop.METRIC_KEYS} if n_up else {}
  episodes = int(sums['episodes'])
  per_episode = lambda total: float(total) / episodes if episodes else None
  metrics.update({
      'train/episodes': episodes,
      'train/return': per_episode(sums['episode_return_sum']),
      'train/return_max': float(sums['episode_return_max']) if episodes else None,
      **({'train/success': per_episode(sums['episode_successes'])} if run.success else {}),
      'perf/fps_policy': fps,
      'perf/fps_train': n_up * cfg.train.batch_size * cfg.train.batch_length / dt,
      'perf/updates_per_s': n_up / dt, 'perf/updates': n_up, 'perf/wall_s': wall_s,
      # Seconds since this process's logs opened: compiling, evaluations, checkpoints too.
      'perf/elapsed_s': time.time() - run.logs[0].start,
      'perf/checkpoint_s': run.ckpt.seconds,      # of it, saving checkpoints (this process)
      'perf/card': run.card,
      'params/total': sum(run.counts.values()),
      **{f'params/{k}': v for k, v in run.counts.items()},
  })
  if peak_bytes is not None:
    metrics['perf/device_peak_gib'] = peak_bytes / 2**30
  return metrics


def _write_logs(logs, writer: VideoWriter, frames: int, rows: list, videos, fps: float,
               finished=()):
  """Each seed's metric line and videos (queued on `writer`), then a line per evaluation that
  finished in the loop (`finished`: (its env frames, per-seed rows, per-seed videos or None));
  the progress line with the seeds' means."""
  for i, (log, metrics) in enumerate(zip(logs, rows)):
    log.write(frames, metrics)
    if videos is not None:
      writer.submit(log.logdir, frames, *videos[i])
  for at, eval_rows, eval_videos in finished:
    for i, (log, metrics) in enumerate(zip(logs, eval_rows)):
      log.write(frames, metrics)
      if eval_videos is not None:
        writer.submit(log.logdir, at, *eval_videos[i])
  shown = [dict(m, **(finished[-1][1][i] if finished else {})) for i, m in enumerate(rows)]
  keys = ('train/return', 'eval/return', 'train/success', 'eval/success')
  logs[0].progress(frames, {k: _mean([m.get(k) for m in shown]) for k in keys
                            if any(k in m for m in shown)}, fps)


def _mean(values):
  known = [v for v in values if v is not None]
  return sum(known) / len(known) if known else None


def _evaluate(run, state, host: dict):
  """(per-seed eval metrics {'eval/return', and 'eval/success' for a task with a success
  criterion}, per-seed video triples or None) of one evaluation: the means over
  run.eval_episodes episodes."""
  programs, seeds, cfg = run.programs, run.seeds, run.cfg
  k = seeds.fold_in(seeds.k_eval, host['evals'])
  returns, successes, frames = programs.evaluate(state.agent.params, k)
  host['evals'] += 1
  videos = None
  if programs.openloop is not None and host['evals'] % cfg.run.video_every == 0:
    true, model = programs.openloop(state.agent.params, state.replay, seeds.fold_in(k, 1))
    videos = list(zip(seeds.split(frames), seeds.split(true), seeds.split(model)))
  rows = _eval_rows(run, returns, successes)
  if programs.probe is not None:
    _probe(run, state, host, seeds.fold_in(k, 2))
  return rows, videos


def _eval_rows(run, returns, successes) -> list:
  """Per-seed eval metrics of one evaluation's episodes (returns, successes [..., E]): their
  mean return, and success rate for a task with a success criterion."""
  return [{'eval/return': float(r.mean()),
           **({'eval/success': float(x.mean())} if run.success else {})}
          for r, x in zip(run.seeds.split(returns), run.seeds.split(successes))]


def _slot(tree, seeds: Seeds, s: int):
  """Slot `s` of EvalSlots leaves, the seed axis kept."""
  return jax.tree_util.tree_map(lambda x: x[:, s] if seeds.n > 1 else x[s], tree)


def _evaluate_in_loop(run, state, host: dict, frames: int, start: bool, last: bool):
  """impl.eval_in_loop after a metric line: (state, the evaluations that finished, as
  `_write_logs` takes them). Finished slots are read and freed; with `start` a free slot starts
  an evaluation of the current parameters (all slots are drained first where none is free,
  which preflight.eval_slots's count avoids); at the run's `last` line all are drained.
  host['eval_slots'] holds each slot's (env frames, evaluation number) or None."""
  programs, seeds = run.programs, run.seeds
  slots = host.setdefault('eval_slots', [None] * state.evaluation.t.shape[-1])
  drain = lambda st: st._replace(evaluation=programs.eval_drain(st.evaluation))
  done = _finished_evals(run, state, slots)
  if start and None not in slots:
    state = drain(state)
    done += _finished_evals(run, state, slots)
  if start:
    s, k = slots.index(None), seeds.fold_in(seeds.k_eval, host['evals'])
    host['evals'] += 1
    state = state._replace(evaluation=programs.eval_start(state.evaluation, state.agent.params,
                                                          np.int32(s), k))
    slots[s] = [frames, host['evals']]
    if programs.probe is not None:
      _probe(run, state, host, seeds.fold_in(k, 2))
  if last:
    state = drain(state)
    done += _finished_evals(run, state, slots)
  return state, done


def _finished_evals(run, state, slots: list) -> list:
  """[(env frames, per-seed eval rows, per-seed videos or None)] of the held slots whose
  episodes have all ended, oldest first; their entries in `slots` become None."""
  ev, seeds = state.evaluation, run.seeds
  running = np.asarray(jax.device_get(ev.running))
  running = running.reshape((-1,) + running.shape[-2:]).any(axis=(0, 2))
  done = []
  for s in sorted((s for s, held in enumerate(slots) if held and not running[s]),
                  key=lambda s: slots[s][0]):
    at, number = slots[s]
    rows = [dict(row, **{'eval/env_frames': at}) for row in _eval_rows(
        run, _slot(ev.returns, seeds, s), _slot(ev.success, seeds, s))]
    videos = None
    if run.programs.openloop is not None and number % run.cfg.run.video_every == 0:
      k = seeds.fold_in(seeds.fold_in(seeds.k_eval, number - 1), 1)
      true, model = run.programs.openloop(_slot(ev.params, seeds, s), state.replay, k)
      episode = _slot(ev.frames, seeds, s)[..., :-1, :, :, :]
      videos = list(zip(seeds.split(episode), seeds.split(true), seeds.split(model)))
    done.append((at, rows, videos))
    slots[s] = None
  return done


def _edges(cfg, seeds: Seeds, chosen):
  """The probe's `edges` argument: each seed's chosen edges (host['kan_edges']), or none yet."""
  if chosen is None:
    edges = probe_lib.no_edges(cfg)
    return jax.tree_util.tree_map(lambda e: jax.numpy.stack([e] * seeds.n), edges) \
        if seeds.n > 1 else edges
  stacked = {m: np.asarray([c[m] for c in chosen], np.int32) for m in chosen[0]}
  return stacked if seeds.n > 1 else {m: e[0] for m, e in stacked.items()}


def _probe(run, state, host: dict, key):
  """Writes each seed's KAN edge functions (probe.py) to its logdir; the first evaluation
  chooses the edges, kept in host['kan_edges'] (and so in the checkpoints)."""
  chosen = host.get('kan_edges')
  out = jax.device_get(run.programs.probe(state.agent.params, state.replay, key,
                                          _edges(run.cfg, run.seeds, chosen)))
  per_seed = [jax.tree_util.tree_map(lambda x, i=i: x[i], out) for i in range(run.seeds.n)] \
      if run.seeds.n > 1 else [out]
  frames = host['iterations'] * preflight.frames_per_iteration(run.cfg)
  host['kan_edges'] = [probe_lib.write_line(log.logdir, frames, o, chosen and chosen[i])
                       for i, (log, o) in enumerate(zip(run.logs, per_seed))]


# ---------------------------------------------------------------------- training

class Run(NamedTuple):
  """What stays fixed while a run trains."""
  cfg: Any
  seeds: Seeds
  programs: Programs
  logs: list
  videos: VideoWriter         # the run's videos, written on a thread of their own
  ckpt: checkpoint.Checkpointer
  counts: dict
  stop: Stop
  iters_per_log: int
  success: bool               # the task has a success criterion: its rate is logged
  card: str                   # the device the run trains on, as its metric lines name it


def restore(ckpt, state, logdir: str, placement: Placement, log_dirs):
  """(state, host counters) of the newest readable checkpoint. The lines past it in each
  seed's metrics.jsonl and kan_functions.jsonl are dropped, so that the resumed run writes
  none twice. Probed KAN edges of another count than probe.SHOWN (a run begun by other code)
  are forgotten, and the next evaluation chooses them anew."""
  try:
    restored = ckpt.restore(state)
  except checkpoint.StateMismatch as e:
    raise UsageError(f'--resume: {e}') from None
  if restored is None:
    raise UsageError(f'--resume: no readable checkpoint in {logdir}')
  state, host, step = restored
  if any(len(e) != probe_lib.SHOWN for seed in host.get('kan_edges') or [] for e in seed.values()):
    host.pop('kan_edges')       # chosen by a probe of other counts: the next evaluation chooses
  dropped = sum(logger.drop_after(os.path.join(d, 'metrics.jsonl'), step) for d in log_dirs)
  for d in log_dirs:
    logger.drop_after(os.path.join(d, probe_lib.FILE), step)
  print(f'train.py: resumed from checkpoint at {step:,} env frames'
        + (f' ({dropped} metric lines past it dropped)' if dropped else ''), flush=True)
  return placement.put(state), host


def _grow_replay(state, seeds: Seeds, placement: Placement, held: int, facts: dict, logdir):
  """The restored state with its replay grown to facts' capacity (replay.grow), and
  run_state.json saying so; the stored data are kept."""
  capacity = facts['replay_capacity_per_env']
  grow = jax.jit(seeds.batched(lambda r: replay_lib.grow(r, capacity)))
  state = placement.put(state._replace(replay=grow(state.replay)))
  with open(os.path.join(logdir, 'run_state.json'), 'w') as f:
    json.dump({k: v for k, v in facts.items() if k != 'restored_capacity_per_env'}, f)
  print(f'train.py: the replay grows from {held:,} to {capacity:,} steps per environment for '
        'the longer run; its data are kept', flush=True)
  return state


def _write_config(cfg, logdir: str, resume: bool, env_frames: int):
  """config.json: the config, and under `code` the commit of each stretch of the run
  (provenance.segments; a resume keeps the stretches before it)."""
  path = os.path.join(logdir, 'config.json')
  previous = None
  if resume:
    with open(path) as f:
      previous = json.load(f).get('code')
  code = provenance.segments(previous, provenance.code_version(), env_frames)
  with open(path, 'w') as f:
    f.write(config.to_json(cfg, code=code))


def state_init(cfg, agent, env, seeds: Seeds, capacity: int):
  """key(s) -> the run's first state (a replay of `capacity` steps per env, the in-loop
  evaluation's slots), vmapped over the seeds where there are several: the structure its
  checkpoints hold."""
  slots = preflight.eval_slots(cfg, env.agent_steps_per_episode)
  return seeds.batched(lambda k: loop.init_state(agent, env, cfg, capacity, k, slots))


def train(cfg, env, agent, logdir: str, resume: bool, facts: dict, stop: Stop,
          deadline: float | None = None) -> int:
  """Trains facts['seeds'] independent agents (seeds run.seed, run.seed + 1, ...) in one
  program: with several, the state gets a leading seed axis (vmap) and each seed logs to
  seedN/; stops at `deadline` (time.time(), or None) as `train_lines` says. Returns the exit
  status (the module docstring)."""
  seeds = Seeds([cfg.run.seed + i for i in range(facts['seeds'])])
  held = facts.get('restored_capacity_per_env', facts['replay_capacity_per_env'])
  init = state_init(cfg, agent, env, seeds, held)
  try:
    placement = Placement(cfg, seeds, init)
  except ValueError as e:
    raise UsageError(str(e)) from None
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
  state = stop.wait(pool.submit(placement.init, init, seeds.k_init), 'initialising', on_stop)
  pool.shutdown(wait=False)
  log_dirs = ([logdir] if seeds.n == 1 else
              [os.path.join(logdir, f'seed{s}') for s in seeds.ids])
  host = {'iterations': 0, 'evals': 0, 'wall_s': 0.0}
  if resume:
    state, host = restore(ckpt, state, logdir, placement, log_dirs)
    if held != facts['replay_capacity_per_env']:
      state = _grow_replay(state, seeds, placement, held, facts, logdir)
  # Written once the state is known to fit: a resume refused before it leaves the run's config
  # as it was (one that fails later leaves a code stretch, which the next resume replaces).
  _write_config(cfg, logdir, resume, host['iterations'] * preflight.frames_per_iteration(cfg))
  counts = agent.param_counts(seeds.first(state.agent.params))
  logs = [logger.Logger(d, preflight.total_frames(cfg), seed=s)
          for d, s in zip(log_dirs, seeds.ids)]
  status, writer = 0, VideoWriter()
  try:
    programs = build_programs(cfg, agent, env, seeds, placement,
                              preflight.call_iterations(cfg), state, stop, on_stop)
    run = Run(cfg, seeds, programs, logs, writer, ckpt, counts, stop,
              preflight.log_iterations(cfg), env.has_success, _card())
    status = train_lines(run, state, host, deadline)
  finally:
    writer.close()
    for log in logs:
      log.close()
    ckpt.close()
  if status in (0, BUDGET):
    _report_done(cfg, logdir, host, logs[0], status == BUDGET)
  return status


BUDGET = 4          # the exit status of a run stopped at its time budget


def train_lines(run: Run, state, host: dict, deadline: float | None) -> int:
  """Metric lines until the run's end, a stop or `deadline`: a line that would leave less than
  one more line's time (the line before's, evaluation and checkpoint included) before it is
  the last (the first line, once the deadline has passed), and ends as the run's last line
  does (its evaluation drained, a checkpoint). Returns the exit status: BUDGET where the
  deadline ended a run short of its frames."""
  status, line_s, total = 0, 0.0, preflight.total_iterations(run.cfg)
  while host['iterations'] < total and status == 0:
    t0 = time.time()
    final = deadline is not None and t0 + 2 * line_s > deadline
    state, status = one_log_interval(run, state, host, final)
    line_s = time.time() - t0
    if final and status == 0 and host['iterations'] < total:
      return BUDGET
  return status


def one_log_interval(run: Run, state, host: dict, final: bool = False):
  """Trains up to one metric line's iterations, then logs, evaluates and checkpoints as due;
  the run's last line, or a `final` one, also evaluates, drains the evaluations in flight and
  checkpoints. Returns (state, the exit status so far: 0 to go on)."""
  cfg, stop = run.cfg, run.stop
  frames_per_iter = preflight.frames_per_iteration(cfg)
  todo = min(run.iters_per_log, preflight.total_iterations(cfg) - host['iterations'])
  t0 = time.time()
  state, sums, done = run_calls(run.programs, cfg, state, todo, stop)
  dt = time.time() - t0
  bad = [s for s, flag in zip(run.seeds.ids, run.seeds.split(state.nonfinite)) if flag]
  if bad:
    print(f'\ntrain.py: a non-finite loss or gradient (seed {", ".join(map(str, bad))}) at '
          f'about {(host["iterations"] + done) * frames_per_iter:,} env frames; stopping. The '
          f'last good checkpoint is kept ({run.ckpt.steps()[-1:] or "none yet"}).',
          file=sys.stderr)
    return state, 3
  host['iterations'] += done
  host['wall_s'] += dt
  frames = host['iterations'] * frames_per_iter
  last = host['iterations'] >= preflight.total_iterations(cfg) or final
  due = lambda every: every and frames // every > (frames - done * frames_per_iter) // every
  fps = done * frames_per_iter / dt
  peak = (jax.devices()[0].memory_stats() or {}).get('peak_bytes_in_use')
  # The last interval finishes the run whole (its evaluation too), even after a signal.
  eval_now = (stop.signum is None or last) and (due(cfg.run.eval_every) or last)
  evaluated, videos = (_evaluate(run, state, host)
                       if run.programs.evaluate is not None and eval_now else (None, None))
  finished = []
  if run.programs.eval_start is not None:
    state, finished = _evaluate_in_loop(run, state, host, frames, eval_now, last)
  rows = [seed_metrics(run, seed_sums, dt, fps, host['wall_s'], peak)
          for seed_sums in run.seeds.sums(sums)]
  for row, extra in zip(rows, evaluated or [{}] * len(rows)):
    row.update(extra)
  _write_logs(run.logs, run.videos, frames, rows, videos, fps, finished)
  if due(cfg.run.checkpoint_every) or last or stop.signum is not None:
    run.ckpt.save(frames, state, host)
  if stop.signum is not None and last:
    print(f'\ntrain.py: signal {stop.signum} came in the last call: the run finished',
          file=sys.stderr)
  elif stop.signum is not None:
    print(f'\ntrain.py: signal {stop.signum}: checkpoint saved at {frames:,} env frames',
          file=sys.stderr)
    return state, stop.status
  return state, 0


def _card() -> str:
  d = jax.devices()[0]
  return 'CPU' if d.platform == 'cpu' else d.device_kind


def _report_done(cfg, logdir: str, host: dict, log, budget: bool = False):
  frames = host['iterations'] * preflight.frames_per_iteration(cfg)
  ret = log.last_eval
  what = (f'stopped at the time budget (--minutes): {frames:,} of {preflight.total_frames(cfg):,}'
          if budget else f'done: {frames:,}')
  print(f'train.py: {what} env frames in {host["wall_s"] / 60:.1f} min of training'
        + (f'; last eval return {ret:.1f}' if ret is not None else '') + f'; logs in {logdir}'
        + ('; --resume continues it' if budget else ''), flush=True)


# ---------------------------------------------------------------------- entry

def main(config_name=None, overrides=(), logdir=None, steps=None, seed=None, resume=False,
         seeds=None, compile_cache=None, allow_cpu=False, dry_run=False,
         stop: Stop | None = None, minutes: float | None = None) -> int:
  """train.py's options in, the exit status out (the module docstring). The signal handlers
  (`stop`, or a new stopping.Stop) stay installed for the run's length. With `minutes` the
  run stops within about that many minutes of this call (train_lines)."""
  stop = stop or Stop()
  deadline = None if minutes is None else time.time() + 60.0 * minutes
  try:
    if minutes is not None and not minutes > 0:
      raise UsageError(f'--minutes {minutes}: must be > 0')
    return _main(config_name, list(overrides), logdir, steps, seed, resume, seeds,
                 compile_cache, allow_cpu, dry_run, stop, deadline)
  except UsageError as e:
    print(f'train.py: {e}', file=sys.stderr)
    return 2
  finally:
    if stop.signum is None:      # after a stop, a late second signal still quits quietly
      stop.restore()


def _main(config_name, overrides, logdir, steps, seed, resume, seeds, compile_cache,
          allow_cpu, dry_run, stop: Stop, deadline: float | None) -> int:
  if seeds is not None and seeds < 1:
    raise UsageError(f'--seeds {seeds}: must be >= 1')
  try:
    if resume and not logdir:   # the run --config and --seed started: its own config.json rules
      logdir = preflight.default_logdir(preflight.load_config(config_name, overrides, steps, seed))
      config_name = None
    cfg = preflight.load_config(config_name, overrides, steps, seed, logdir if resume else None)
    nets.check_config(cfg)
    task_table(cfg)
  except config.ConfigError as e:
    raise UsageError(f'config error: {e}') from None
  if dry_run:
    preflight.dry_run(cfg, make_env(cfg).action_size)
    return 0
  logdir = logdir or preflight.default_logdir(cfg)
  preflight.check_logdir(logdir, resume)
  newest = preflight.checkpoint_steps(logdir)[-1:]
  if (resume and newest[0] >= preflight.total_frames(cfg)
      and checkpoint.intact(os.path.join(logdir, 'checkpoints', str(newest[0])))):
    print(f'train.py: the run in {logdir} is complete ({newest[0]:,} env frames of run.steps = '
          f'{cfg.run.steps:,}); nothing to do (--steps N continues it)')
    return 0
  created = preflight.prepare_logdir(logdir)
  try:
    # JAX's lowering shares a private function between programs of one process, so a program
    # traced after other runs' differs in its names and misses the compilation cache; traced
    # afresh, each run's programs are a new process's.
    jax.clear_caches()
    env = make_env(cfg)
    agent = Agent(cfg, env.action_size)
    facts = preflight.run_facts(cfg, logdir, resume, seeds)
    preflight.check_cpu_time(cfg, agent, facts['seeds'], allow_cpu)
    preflight.check_device_memory(cfg, env.action_size, facts, jax.device_count())
  except BaseException:           # whatever stops the start leaves no empty logdir behind
    preflight.unprepare_logdir(logdir, created)
    raise
  notes = preflight.steps_note(cfg), preflight.training_note(cfg), preflight.call_note(cfg)
  for note in notes:
    if note:
      print(f'train.py: {note}', flush=True)
  preflight.configure_compile_cache(compile_cache)
  return train(cfg, env, agent, logdir, resume, facts, stop, deadline)
