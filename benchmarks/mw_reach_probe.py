"""Where a trained MetaWorld Reach agent puts its hand, against its goal, as the camera sees it.

python benchmarks/mw_reach_probe.py runs/mw_reach_baseline-seed0                # 64 episodes
python benchmarks/mw_reach_probe.py runs/mw_reach_baseline-seed0 --episodes 16

Restores the run's newest readable checkpoint as `train.py --resume` would and plays
`--episodes` episodes with its policy as an evaluation does (sampled actions, fresh goals),
recording the hand (the fingertips' midpoint, reach-v3's tcp) and the goal at every agent
step. At each episode's closest approach the hand's error e = tcp - goal splits into the part
along the env's camera's ray (`corner2`) through the goal, |e . u| with u = (goal - camera) / |goal -
camera| (the goal's depth, which its 1-2 pixels barely show: benchmarks/mw_goal_view.py), and
the part across it, |e - (e . u) u| (its place in the image). An agent that sees where the goal
is in the image but not how far reaches it across the ray and misses along it.

One JSON line: the episodes' success (the hand within 5 cm at a recorded step; `success_env`:
the env's own, at the post-step states), their median return, and the closest distance and
its two parts in cm (median, p90), over all episodes and over those that failed.
"""

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def split_errors(tcp: np.ndarray, goal: np.ndarray, camera: np.ndarray) -> dict:
  """tcp [E, T, 3], goal [E, 3], camera [3] -> per episode [E]: 'distance' (closest over T),
  'along' and 'across' (the camera ray's parts of the error at that step), in metres."""
  err = tcp - goal[:, None]
  dist = np.linalg.norm(err, axis=-1)
  closest = err[np.arange(len(err)), dist.argmin(1)]
  u = goal - camera
  u /= np.linalg.norm(u, axis=1, keepdims=True)
  along = np.einsum('ei,ei->e', closest, u)
  across = np.linalg.norm(closest - along[:, None] * u, axis=1)
  return {'distance': dist.min(1), 'along': np.abs(along), 'across': across}


def summary(parts: dict, radius: float) -> dict:
  """The JSON figures of split_errors' parts: success share, and cm medians / p90s over all
  episodes and over the failed ones."""
  failed = parts['distance'] > radius
  cm = lambda x, q: round(float(np.percentile(x, q)) * 100, 2) if len(x) else None
  out = {'episodes': len(failed), 'success': float(np.mean(~failed))}
  for name, mask in (('all', np.ones_like(failed)), ('failed', failed)):
    out[name] = {f'{k}_cm': {'median': cm(v[mask], 50), 'p90': cm(v[mask], 90)}
                 for k, v in parts.items()}
  return out


def _fail(message: str):
  raise SystemExit(f'mw_reach_probe.py: {message}')


def restore_policy(logdir: str):
  """(env, agent, params, env frames) of the run's newest readable checkpoint, restored into
  a state of the run's structure as `train.py --resume` restores it."""
  import jax
  from mjx_kandreamer import checkpoint, config, parallel, preflight, trainer
  from mjx_kandreamer.agent import Agent
  try:
    cfg = preflight.load_config(None, [], resume_logdir=logdir)
  except (config.ConfigError, preflight.UsageError) as e:
    _fail(str(e))
  if cfg.env.task != 'metaworld_reach':
    _fail(f'{logdir}: env.task is {cfg.env.task!r}, not metaworld_reach')
  facts = preflight.run_facts(cfg, logdir, True, None)
  if facts['seeds'] != 1:
    _fail(f'{logdir}: a --seeds {facts["seeds"]} run; probe a one-seed run')
  if not preflight.checkpoint_steps(logdir):
    _fail(f'{logdir}: no checkpoint')
  env = trainer.make_env(cfg)
  agent = Agent(cfg, env.action_size)
  init = trainer.state_init(cfg, agent, env, parallel.Seeds([cfg.run.seed]),
                            facts['replay_capacity_per_env'])
  template = jax.eval_shape(init, jax.random.PRNGKey(0))
  ckpt = checkpoint.Checkpointer(os.path.join(logdir, 'checkpoints'), cfg.run.keep_checkpoints)
  restored = ckpt.restore(template)
  ckpt.close()
  if restored is None:
    _fail(f'{logdir}: no readable checkpoint')
  state, _, step = restored
  return env, agent, state.agent.params, step


def play(env, agent, params, episodes: int, seed: int):
  """(tcp [E, T, 3], goal [E, 3], returns [E], env successes [E]) of `episodes` fresh
  episodes of the policy, as an evaluation plays them."""
  import jax
  from mjx_kandreamer import loop
  record = lambda s: (jax.vmap(env.tcp)(s.pipeline_state), jax.vmap(env.goal)(s.pipeline_state))
  evaluate = jax.jit(loop.make_evaluate(agent, env, episodes, record=record))
  returns, success, (tcp, goal) = evaluate(params, jax.random.PRNGKey(seed))
  return (np.asarray(tcp).transpose(1, 0, 2), np.asarray(goal)[0], np.asarray(returns),
          np.asarray(success))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument('logdir')
  p.add_argument('--episodes', type=int, default=64)
  p.add_argument('--seed', type=int, default=0)
  p.add_argument('--compile-cache', default=None,
                 help="JAX's compilation cache folder, as train.py's (none: off)")
  args = p.parse_args(argv)
  if args.episodes < 1:
    p.error(f'--episodes must be >= 1, got {args.episodes}')
  if not os.path.isfile(os.path.join(args.logdir, 'config.json')):
    p.error(f'{args.logdir}: no config.json (not a run logdir)')
  from benchmarks import mw_goal_view
  from envs import metaworld_reach as mw
  from mjx_kandreamer import preflight
  preflight.configure_compile_cache(args.compile_cache)
  env, agent, params, step = restore_policy(args.logdir)
  tcp, goal, returns, success = play(env, agent, params, args.episodes, args.seed)
  camera, _ = mw_goal_view.camera(env.scene, env.image_size)
  out = summary(split_errors(tcp, goal, camera), mw.TARGET_RADIUS)
  print(json.dumps(dict(logdir=args.logdir, env_frames=step, success_env=float(success.mean()),
                        return_median=float(np.median(returns)), **out)))
  return 0


if __name__ == '__main__':
  sys.exit(main())
