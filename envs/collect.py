"""Vectorised many-env data collection: N environments, K agent steps, one jitted scan.

python -m envs.collect --env walker_walk --num-envs 16 --steps 500 --policy random \
    --out data/walker_random.npz

Writes a compressed .npz with image [K, N, H, W, 3] uint8, action [K, N, A], reward, is_first,
is_last, is_terminal [K, N] (row k holds the observation after k steps and the action taken
from it), and prints frames/s and the returns of the episodes that finished.
Policies: random (uniform in [-1, 1]), zero, sine (a fixed gait-like open-loop pattern).
"""

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.walker import RENDER_BACKENDS

POLICIES = ('random', 'zero', 'sine')


def make_policy(name, action_size):
  if name == 'random':
    return lambda key, t, n: jax.random.uniform(key, (n, action_size), minval=-1.0, maxval=1.0)
  if name == 'zero':
    return lambda key, t, n: jnp.zeros((n, action_size))
  if name == 'sine':
    phase = jnp.arange(action_size) * (2 * jnp.pi / action_size)
    return lambda key, t, n: jnp.broadcast_to(jnp.sin(0.2 * t + phase), (n, action_size))
  raise ValueError(f'unknown policy {name!r}; known: {", ".join(POLICIES)}')


def collect(env, policy, num_envs, num_steps, seed=0):
  """Runs the batch for num_steps agent steps on the device: (numpy records, physics resets,
  seconds stepping, seconds compiling)."""
  key_reset, key_act = jax.random.split(jax.random.PRNGKey(seed))

  @jax.jit
  def run(key_reset, key_act):
    state = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))

    def body(state, inputs):
      t, key = inputs
      action = policy(key, t, num_envs)
      record = dict(image=state.obs, action=action, reward=state.reward,
                    is_first=state.info['is_first'], is_last=state.info['is_last'],
                    is_terminal=state.info['is_terminal'],
                    episode_return=state.info['episode_return'])
      return jax.vmap(env.step)(state, action), record

    inputs = (jnp.arange(num_steps), jax.random.split(key_act, num_steps))
    state, records = jax.lax.scan(body, state, inputs)
    return records, state.metrics['physics_resets']

  t0 = time.perf_counter()
  compiled = run.lower(key_reset, key_act).compile()   # compiled once, run once
  t1 = time.perf_counter()
  records, resets = jax.block_until_ready(compiled(key_reset, key_act))
  seconds = time.perf_counter() - t1
  return jax.tree_util.tree_map(np.asarray, records), int(np.sum(resets)), seconds, t1 - t0


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--env', default='walker_walk', choices=envs.names())
  p.add_argument('--num-envs', type=int, default=16)
  p.add_argument('--steps', type=int, default=500, help='agent steps per environment')
  p.add_argument('--policy', default='random', choices=POLICIES)
  p.add_argument('--action-repeat', type=int, default=2)
  p.add_argument('--image-size', type=int, default=64)
  p.add_argument('--render-backend', default='xla', choices=RENDER_BACKENDS,
                 help="envs.make's render_backend ('pallas': one kernel per pixel tile, for GPUs)")
  p.add_argument('--seed', type=int, default=0)
  p.add_argument('--out', required=True, help='.npz file to write')
  args = p.parse_args(argv)
  if args.num_envs < 1 or args.steps < 1:
    p.error('--num-envs and --steps must be positive')
  out_dir = os.path.dirname(os.path.abspath(args.out))
  try:
    os.makedirs(out_dir, exist_ok=True)
    if not os.access(out_dir, os.W_OK):
      raise PermissionError('not writable')
  except OSError as e:
    print(f'envs.collect: --out {args.out}: cannot write to {out_dir}: {e}', file=sys.stderr)
    return 2

  env = envs.make(args.env, action_repeat=args.action_repeat, image_size=args.image_size,
                  render_backend=args.render_backend)
  policy = make_policy(args.policy, env.action_size)
  records, resets, seconds, compile_s = collect(env, policy, args.num_envs, args.steps, args.seed)
  episode_returns = records.pop('episode_return')[records['is_last']]
  tmp = args.out + '.tmp.npz'
  np.savez_compressed(tmp, **records)
  os.replace(tmp, args.out)
  frames = args.num_envs * args.steps
  print(f'{frames} agent steps ({frames * env.action_repeat} env frames) in {seconds:.2f} s '
        f'after {compile_s:.1f} s compiling: {frames / seconds:.0f} agent steps/s, '
        f'{frames * env.action_repeat / seconds:.0f} env frames/s on {jax.devices()[0].platform}')
  if len(episode_returns):
    print(f'{len(episode_returns)} episodes finished: return mean {episode_returns.mean():.1f}, '
          f'min {episode_returns.min():.1f}, max {episode_returns.max():.1f}')
  else:
    print('no episode finished (an episode is '
          f'{env.agent_steps_per_episode} agent steps)')
  if resets:
    print(f'{resets} episodes restarted after non-finite physics')
  print(f'wrote {args.out}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
