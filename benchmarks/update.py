"""Milliseconds per full DreamerV3 update (world model + imagination + actor + critic + optimizer).

python benchmarks/update.py --configs baseline fkan_pred --out bench_update.jsonl
python benchmarks/update.py --configs baseline --set impl.imagine_unroll=1    # a lever

Each config runs in its own process (so peak device memory is per config), at the config's
real sizes (B=16, T=64 + 1 context step, horizon 15 for the paper's values). The batch is
random uint8 frames and random actions/rewards (never zeros), with the replay-context latents
drawn at random too. Reported: compile seconds; median ms of a synchronised single update
(`single_ms`); ms per update when `--queue` updates are dispatched back to back and synchronised
once (`queued_ms`, what a training loop sees); ms per update inside one jitted lax.scan over
`--queue` updates (`scan_ms`, the fused loop's form); peak device memory.
"""

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def fake_batch(cfg, key, action_size: int):
  import jax
  import jax.numpy as jnp
  t = cfg.train
  b, n = t.batch_size, t.batch_length + t.replay_context
  m = cfg.model
  ks = jax.random.split(key, 5)
  size = cfg.env.image_size
  first = jnp.zeros((b, n), bool).at[:, 0].set(True)
  return dict(
      image=jax.random.randint(ks[0], (b, n, size, size, 3), 0, 256).astype(jnp.uint8),
      action=jax.random.uniform(ks[1], (b, n, action_size), minval=-1, maxval=1),
      reward=jax.random.uniform(ks[2], (b, n)),
      is_first=first, is_last=jnp.zeros((b, n), bool), is_terminal=jnp.zeros((b, n), bool),
      deter=jnp.tanh(jax.random.normal(ks[3], (b, n, m.deter))),
      stoch=jax.nn.one_hot(jax.random.randint(ks[4], (b, n, m.stoch), 0, m.classes), m.classes))


def scan_inputs(agent, cfg, seed: int = 0):
  """(params, start, prev_actions, obs, embed): what the posterior scan reads in one update on
  fake_batch, with the encoder applied (update_parts.py, observe_grads.py)."""
  import jax
  params = jax.jit(agent.init_params)(jax.random.PRNGKey(seed))
  start, prev, obs = agent.split_context(fake_batch(cfg, jax.random.PRNGKey(1), agent.action_size))
  embed = jax.jit(lambda p, x: agent.encoder.apply({'params': p}, x))(params['encoder'], obs['image'])
  return params, start, prev, obs, embed


def _timed(compiled, state, batch, keys, repeats: int, queue: int):
  """(state, last metrics, seconds of each synchronised single update, seconds per update of
  `queue` queued ones) after 3 warm updates."""
  import jax
  for i in range(3):
    state, metrics, _ = compiled(state, batch, keys[i])
  jax.block_until_ready(state)
  times = []
  for i in range(repeats):
    t0 = time.perf_counter()
    state, metrics, _ = compiled(state, batch, keys[3 + i])
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - t0)
  t0 = time.perf_counter()
  for i in range(queue):
    state, metrics, _ = compiled(state, batch, keys[3 + repeats + i])
  jax.block_until_ready(state)
  return state, metrics, times, (time.perf_counter() - t0) / queue


def _scan_ms(agent, state, batch, queue: int) -> float:
  """ms per update inside one jitted lax.scan over `queue` updates (the fused loop's form),
  timed on its second call."""
  import jax

  def many(state, keys):
    def body(s, k):
      s, m, _ = agent.update(s, batch, k)
      return s, m['loss/total']
    return jax.lax.scan(body, state, keys)

  keys = jax.random.split(jax.random.PRNGKey(4), queue)
  c = jax.jit(many, donate_argnums=0).lower(state, keys).compile()
  state, _ = c(state, keys)
  jax.block_until_ready(state)
  t0 = time.perf_counter()
  state, _ = c(state, keys)
  jax.block_until_ready(state)
  return round(1e3 * (time.perf_counter() - t0) / queue, 2)


def run_one(name, overrides, repeats, queue, scan, trace_dir=None, hlo_out=None):
  """Compiles one update at the config's sizes and times it (the module docstring's figures);
  with `trace_dir` a device trace of 3 queued updates."""
  import jax
  from benchmarks.common import action_size, device_name, device_trace, peak_gib, timing_lock
  from mjx_kandreamer import agent as agent_lib
  from mjx_kandreamer import config
  cfg = config.load(name, overrides)
  agent = agent_lib.Agent(cfg, action_size(cfg))
  state = jax.jit(agent.init_state)(jax.random.PRNGKey(0))
  batch = fake_batch(cfg, jax.random.PRNGKey(1), agent.action_size)
  t0 = time.perf_counter()
  compiled = jax.jit(agent.update, donate_argnums=0).lower(
      state, batch, jax.random.PRNGKey(2)).compile()
  compile_s = time.perf_counter() - t0
  if hlo_out:                      # the optimised program: count kernels per step offline
    with open(hlo_out, 'w') as f:
      f.write(compiled.as_text())
  with timing_lock():                # the timed part: one process at a time on the device
    keys = jax.random.split(jax.random.PRNGKey(3), repeats + queue + 3)
    state, metrics, times, queued = _timed(compiled, state, batch, keys, repeats, queue)
    record = dict(config=name, overrides=list(overrides), device=device_name(),
                  jax=jax.__version__, compile_s=round(compile_s, 1),
                  single_ms=round(1e3 * statistics.median(times), 2),
                  single_min_ms=round(1e3 * min(times), 2), queued_ms=round(1e3 * queued, 2),
                  repeats=repeats, queue=queue, finite=bool(metrics['opt/finite']),
                  batch=[cfg.train.batch_size, cfg.train.batch_length + cfg.train.replay_context],
                  horizon=cfg.ac.imag_horizon, dtype=cfg.impl.compute_dtype)
    if trace_dir:                    # 3 queued updates
      with device_trace(trace_dir):
        for i in range(3):
          state, metrics, _ = compiled(state, batch, keys[i])
        jax.block_until_ready(state)
    if scan:
      record['scan_ms'] = _scan_ms(agent, state, batch, queue)
  peak = peak_gib()
  if peak is not None:
    record['peak_gib'] = peak
  return record


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--configs', nargs='+', default=['baseline'])
  p.add_argument('--set', dest='overrides', action='append', default=[])
  p.add_argument('--repeats', type=int, default=30)
  p.add_argument('--queue', type=int, default=30)
  p.add_argument('--scan', action='store_true', help='also time a lax.scan over --queue updates')
  p.add_argument('--out', default=None)
  p.add_argument('--trace', default=None, metavar='DIR',
                 help='also write a profiler trace of 3 updates to DIR/CONFIG')
  p.add_argument('--hlo', default=None, metavar='DIR',
                 help="also write the compiled update's optimised HLO to DIR/CONFIG.hlo.txt")
  p.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args.child:
    name = args.configs[0]
    trace = os.path.join(args.trace, name) if args.trace else None
    hlo = os.path.join(args.hlo, f'{name}.hlo.txt') if args.hlo else None
    for path in (args.trace, args.hlo):
      if path:
        os.makedirs(path, exist_ok=True)
    print(json.dumps(run_one(name, args.overrides, args.repeats, args.queue, args.scan,
                             trace, hlo)))
    return
  from benchmarks.common import run_per_config
  child = ['--repeats', str(args.repeats), '--queue', str(args.queue)]
  child += ['--scan'] if args.scan else []
  child += (['--trace', args.trace] if args.trace else []) + (['--hlo', args.hlo] if args.hlo else [])
  rows = run_per_config(__file__, args.configs, child, args.out, args.overrides)
  print(f'\n{"config":<10} {"compile s":>9} {"single ms":>9} {"queued ms":>9} {"scan ms":>8} {"peak GiB":>8}')
  for r in rows:
    print(f'{r["config"]:<10} {r["compile_s"]:>9} {r["single_ms"]:>9} {r["queued_ms"]:>9} '
          f'{r.get("scan_ms", "-"):>8} {r.get("peak_gib", "-"):>8}')


if __name__ == '__main__':
  main()
