"""Where one DreamerV3 update's time goes: each piece jitted and timed on its own.

python benchmarks/update_parts.py --configs baseline --out bench_parts.jsonl
python benchmarks/update_parts.py --configs baseline --set impl.observe_unroll=1
python benchmarks/update_parts.py --pieces observe --set impl.observe_unroll=4

Pieces, at the config's real sizes (the batch of benchmarks/update.py):
  encoder     forward + backward of the encoder on B x T frames
  decoder     forward + backward of the decoder from B x T features
  observe     forward + backward of the posterior scan over T steps (Agent.observe)
  imagine     forward of the imagination rollout from all B x T posteriors (no gradient,
              as in the loss), with the actor sampling inside the scan
  heads       forward + backward of reward, continue, critic on the imagined features and of
              the actor's log-probability (the non-sequential actor-critic work)
  update      the whole update (loss, gradient, AGC + LaProp, slow critic), for the sum check
Each is a separate program, so the pieces' sum can exceed the whole (XLA fuses across pieces
inside one program) or fall short of it (the losses and optimizer are not a piece).
"""

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


PIECES = ('encoder', 'decoder', 'observe', 'imagine', 'heads', 'update')


def run_one(name, overrides, repeats, only=PIECES):
  import jax
  import jax.numpy as jnp
  from benchmarks.common import device_name, time_fn
  from benchmarks.update import fake_batch, scan_inputs
  from mjx_kandreamer import agent as agent_lib
  from mjx_kandreamer import config
  from mjx_kandreamer import rssm as rssm_lib
  cfg = config.load(name, overrides)
  from benchmarks.common import action_size
  agent = agent_lib.Agent(cfg, action_size(cfg))
  params, start, prev, obs, embed = scan_inputs(agent, cfg)
  batch = fake_batch(cfg, jax.random.PRNGKey(1), agent.action_size)
  b, t = obs['is_first'].shape
  dt = agent.dtype
  feat_of = agent_lib.features                  # the agent's own [deter, flat stoch] feature
  states, _, _, _ = jax.jit(lambda p: agent.observe(
      p, start, prev, embed, obs['is_first'], jax.random.PRNGKey(2)))(params['rssm'])
  feat = feat_of(states)
  n = b * t
  starts = jax.tree_util.tree_map(lambda x: x.reshape(n, *x.shape[2:]), states)
  key = jax.random.PRNGKey(5)

  def encoder(p):
    return jax.value_and_grad(lambda p: jnp.sum(agent.encoder.apply({'params': p}, obs['image'])
                                                .astype(jnp.float32)))(p)

  def decoder(p):
    return jax.value_and_grad(lambda p: jnp.sum(agent.decoder.apply({'params': p}, feat.astype(dt))
                                                .astype(jnp.float32)))(p)

  def observe(p):
    def f(p):
      s, post, prior, _ = agent.observe(p, start, prev, embed, obs['is_first'], key)
      return jnp.sum(s.deter) + jnp.sum(post) + jnp.sum(prior)
    return jax.value_and_grad(f)(p)

  def imagine(p):
    policy = lambda s, eps: agent.actor_dist(p['actor'], feat_of(s)).sample_from_noise(eps)
    return rssm_lib.imagine(agent.rssm, {'params': p['rssm']}, starts, policy,
                            cfg.ac.imag_horizon, key, agent.action_size,
                            unroll=cfg.impl.imagine_unroll)

  img_states, img_actions = jax.jit(imagine)(params)
  img_feat = jnp.swapaxes(feat_of(img_states), 0, 1)
  img_actions = jnp.swapaxes(img_actions, 0, 1)

  def heads(p):
    def f(p):
      total = 0.0
      for name in ('reward', 'continue', 'critic'):
        total += jnp.sum(agent.heads[name].apply({'params': p[name]}, img_feat))
      return total + jnp.sum(agent.actor_dist(p['actor'], img_feat).log_prob(img_actions))
    return jax.value_and_grad(f)(p)

  state = jax.jit(agent.init_state)(jax.random.PRNGKey(0))
  update = jax.jit(agent.update)
  pieces = {'encoder': (encoder, params['encoder']), 'decoder': (decoder, params['decoder']),
            'observe': (observe, params['rssm']), 'imagine': (imagine, params),
            'heads': (heads, params), 'update': (lambda s: update(s, batch, key)[1], state)}
  record = dict(config=name, overrides=list(overrides), device=device_name(), jax=jax.__version__,
                batch=[b, t], horizon=cfg.ac.imag_horizon, dtype=cfg.impl.compute_dtype,
                observe_unroll=cfg.impl.observe_unroll,
                imagine_unroll=cfg.impl.imagine_unroll)
  for piece, (fn, arg) in pieces.items():
    if piece in only:
      med, _ = time_fn(jax.jit(fn), arg, warmup=2, repeats=repeats)
      record[f'{piece}_ms'] = round(1e3 * med, 3)
  if set(PIECES) <= set(only):
    record['sum_of_pieces_ms'] = round(sum(record[f'{p}_ms'] for p in pieces if p != 'update'), 3)
  return record


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--configs', nargs='+', default=['baseline'])
  p.add_argument('--set', dest='overrides', action='append', default=[])
  p.add_argument('--repeats', type=int, default=20)
  p.add_argument('--out', default=None)
  p.add_argument('--pieces', nargs='+', default=list(PIECES), choices=PIECES,
                 help='time only these pieces (the setup still runs the encoder and observe once)')
  p.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args.child:
    print(json.dumps(run_one(args.configs[0], args.overrides, args.repeats, args.pieces)))
    return
  from benchmarks.common import run_per_config
  run_per_config(__file__, args.configs, ['--repeats', str(args.repeats), '--pieces', *args.pieces],
                 args.out, args.overrides)


if __name__ == '__main__':
  main()
