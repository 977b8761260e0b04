"""The fused training loop: collect, replay, learn, in one jitted program over one state pytree.

`TrainState` holds everything a run needs (agent params and optimizer state, replay, the
vmapped environment states, the policy's recurrent carry, RNG, counters), so checkpointing
saves it whole. `make_train_step(...)(state)` runs `iterations` loop iterations under lax.scan;
each iteration
  1. acts in all `num_envs` environments with the policy (sampled, as DreamerV3),
  2. writes the step (observation, action, reward, flags, latent) into the replay,
  3. steps the environments (vmap),
  4. runs the updates the train ratio asks for (replayed steps per agent step): the credit
     grows by train_ratio * num_envs / (B * T) per iteration once the replay holds B * T
     steps; each update samples B windows, trains, and writes the fresh latents back.
With `fused=False` (impl.fuse_updates = false) step 4 only adds to the credit and the host
runs the due updates afterwards, one jitted `update_step` each: XLA:CPU runs convolution
gradients far slower inside a loop body than as a top-level program (BENCHMARKS.md), so the
CPU smoke config uses this form.
An update whose loss or gradient is not finite is not applied; `state.nonfinite` says so and
the host stops the run without saving it. The host receives only metric sums.

Evaluation (`make_evaluate`) plays one episode per eval environment with the sampled policy
of one parameter snapshot. With `impl.eval_in_loop` the same episodes run inside the training
calls instead: `state.evaluation` (EvalSlots) holds S snapshots in flight, each on its own
environments, stepped in one vmapped env step with the training environments (the step is
latency-bound, so the extra environments cost little), and `make_eval_drain` finishes them.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mjx_kandreamer import replay as replay_lib
from mjx_kandreamer.agent import Agent, AgentState, PolicyCarry


class TrainState(NamedTuple):
  agent: AgentState
  replay: replay_lib.Replay
  env_state: Any              # brax State batched over environments
  carry: PolicyCarry
  rng: jax.Array
  credit: jax.Array           # pending updates (float)
  agent_steps: jax.Array      # over all environments
  nonfinite: jax.Array        # a skipped non-finite update happened
  evaluation: Any = None      # EvalSlots with impl.eval_in_loop, else None


class EvalSlots(NamedTuple):
  """S evaluations in flight, E environments each: slot s plays E episodes with the policy of
  params[s] from the reset its key drew; `running` is False once an episode has ended."""
  params: Any                 # agent params, leading slot axis [S, ...]
  env_state: Any              # brax State [S, E]
  carry: PolicyCarry          # [S, E]
  keys: jax.Array             # [S, steps, 2] the policy's key at each step
  t: jax.Array                # [S] steps played
  returns: jax.Array          # [S, E]
  success: jax.Array          # [S, E] the task's success at any step
  running: jax.Array          # [S, E]
  frames: jax.Array           # [S, steps + 1, H, W, 3] env 0's frames; the last is scratch


def updates_per_iteration(cfg) -> float:
  t = cfg.train
  return t.train_ratio * t.num_envs / (t.batch_size * t.batch_length)


def window(cfg) -> tuple[int, int]:
  """(sequence length K + T, replayed steps needed before training starts: B * T)."""
  t = cfg.train
  return t.batch_length + t.replay_context, t.batch_size * t.batch_length


def iterations_before_training(cfg) -> int:
  """Loop iterations after which the replay feeds the first update (`replay.ready` on
  `window`): a window of steps in every environment and B * T steps in all."""
  length, min_steps = window(cfg)
  return max(length, -(-min_steps // cfg.train.num_envs))


def replay_capacity(cfg, total_agent_steps: int) -> int:
  """Steps per environment: the config's capacity, or the whole run where that is smaller
  (a FIFO that never evicts before the run ends needs no more)."""
  t = cfg.train
  steps = min(t.replay_capacity, max(total_agent_steps, t.num_envs * window(cfg)[0]))
  return -(-steps // t.num_envs)


def init_state(agent: Agent, env, cfg, capacity: int, key, eval_slots: int = 0) -> TrainState:
  """The run's first state; with `eval_slots` S > 0 (impl.eval_in_loop) S idle EvalSlots of
  cfg.run.eval_episodes environments each."""
  t, m = cfg.train, cfg.model
  k_agent, k_env, k_run = jax.random.split(key, 3)
  agent_state = agent.init_state(k_agent)
  replay = replay_lib.create(t.num_envs, capacity, cfg.env.image_size, env.action_size,
                             m.deter, m.stoch)
  env_state = jax.vmap(env.reset)(jax.random.split(k_env, t.num_envs))
  evaluation = (idle_eval_slots(agent, env, agent_state.params, eval_slots,
                                cfg.run.eval_episodes, jax.random.fold_in(k_env, 1))
                if eval_slots else None)
  return TrainState(agent_state, replay, env_state, agent.initial_carry(t.num_envs), k_run,
                    jnp.ones((), jnp.float32), jnp.zeros((), jnp.int32), jnp.zeros((), bool),
                    evaluation)


def idle_eval_slots(agent: Agent, env, params, slots: int, num_envs: int, key) -> EvalSlots:
  """`slots` EvalSlots with nothing running (their environments reset, their parameters
  zero)."""
  steps = env.agent_steps_per_episode
  env_state = jax.vmap(jax.vmap(env.reset))(
      jax.random.split(key, slots * num_envs).reshape(slots, num_envs, -1))
  per_slot = lambda x: jnp.broadcast_to(x, (slots,) + x.shape)
  off = jnp.zeros((slots, num_envs), bool)
  return EvalSlots(
      jax.tree_util.tree_map(lambda x: jnp.zeros((slots,) + x.shape, x.dtype), params),
      env_state, jax.tree_util.tree_map(per_slot, agent.initial_carry(num_envs)),
      jnp.zeros((slots, steps) + key.shape, key.dtype), jnp.zeros((slots,), jnp.int32),
      jnp.zeros((slots, num_envs), jnp.float32), off, off,
      jnp.zeros((slots, steps + 1) + env_state.obs.shape[2:], env_state.obs.dtype))


METRIC_KEYS = ('loss/total', 'loss/image', 'loss/reward', 'loss/continue', 'loss/dyn',
               'loss/rep', 'loss/policy', 'loss/value', 'loss/repval', 'ac/retnorm_scale',
               'ac/policy_entropy', 'ac/return', 'ac/value', 'opt/grad_norm', 'wm/post_entropy')


def zero_sums():
  sums = {k: jnp.zeros((), jnp.float32) for k in METRIC_KEYS}
  sums.update({'updates': jnp.zeros((), jnp.int32), 'episodes': jnp.zeros((), jnp.int32),
               'episode_return_sum': jnp.zeros((), jnp.float32),
               'episode_return_max': jnp.full((), -jnp.inf, jnp.float32),
               'episode_successes': jnp.zeros((), jnp.int32)})
  return sums


def _make_one_update(agent: Agent, cfg, constrain=None):
  """`constrain` (parallel.batch_constraint) splits the sampled batch over the devices."""
  t = cfg.train
  length, _ = window(cfg)
  classes = cfg.model.classes

  def one_update(carry):
    agent_state, replay, key, sums, nonfinite = carry
    key, k_sample, k_update = jax.random.split(key, 3)
    env_idx, idx = replay_lib.sample_indices(replay, k_sample, t.batch_size, length)
    batch = replay_lib.gather(replay, env_idx, idx, classes)
    if constrain is not None:
      batch = constrain(batch)
    new_state, metrics, latents = agent.update(agent_state, batch, k_update)
    ok = metrics['opt/finite']
    agent_state = jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o), new_state, agent_state)
    # A non-finite update writes back the latents it read. A masked write, not a lax.cond over
    # the replay: XLA copies the whole latent store through a conditional, twice per update.
    t_lat = latents.deter.shape[1]
    keep = lambda new, old: jnp.where(ok, new, old[:, -t_lat:].astype(new.dtype))
    replay = replay_lib.write_latents(replay, env_idx, idx,
                                      keep(latents.deter, batch['deter']),
                                      keep(latents.stoch, batch['stoch']))
    sums = dict(sums)
    for k in METRIC_KEYS:
      sums[k] = sums[k] + jnp.where(ok, metrics[k], 0.0)
    sums['updates'] = sums['updates'] + ok.astype(jnp.int32)
    return agent_state, replay, key, sums, nonfinite | ~ok

  return one_update


def make_update_step(agent: Agent, cfg, constrain=None):
  """(state, sums) -> (state, sums): one update outside the fused loop (fused=False)."""
  one_update = _make_one_update(agent, cfg, constrain)

  def update_step(state: TrainState, sums):
    rng, key = jax.random.split(state.rng)
    agent_state, replay, _, sums, nonfinite = one_update(
        (state.agent, state.replay, key, sums, state.nonfinite))
    return state._replace(agent=agent_state, replay=replay, rng=rng, nonfinite=nonfinite,
                          credit=state.credit - 1.0), sums

  return update_step


def make_train_step(agent: Agent, env, cfg, iterations: int, fused: bool = True,
                    constrain=None):
  """state -> (state, metric sums) over `iterations` loop iterations (jit it)."""
  t = cfg.train
  length, min_steps = window(cfg)
  per_iter = updates_per_iteration(cfg)
  step_env = jax.vmap(env.step)
  one_update = _make_one_update(agent, cfg, constrain)

  def iteration(carry, _):
    state, sums = carry
    rng, k_pol, k_upd = jax.random.split(state.rng, 3)
    env_state = state.env_state
    info = env_state.info
    action, policy_carry = agent.policy(state.agent.params, state.carry, env_state.obs,
                                        info['is_first'], k_pol)
    replay = replay_lib.add(state.replay, dict(
        image=env_state.obs, action=action, reward=env_state.reward, is_first=info['is_first'],
        is_last=info['is_last'], is_terminal=info['is_terminal'],
        deter=policy_carry.latent.deter, stoch=policy_carry.latent.stoch))
    finished = info['is_last']
    sums = dict(sums)
    sums['episodes'] = sums['episodes'] + jnp.sum(finished.astype(jnp.int32))
    sums['episode_return_sum'] = sums['episode_return_sum'] + jnp.sum(
        jnp.where(finished, info['episode_return'], 0.0))
    sums['episode_return_max'] = jnp.maximum(sums['episode_return_max'], jnp.max(
        jnp.where(finished, info['episode_return'], -jnp.inf)))
    sums['episode_successes'] = sums['episode_successes'] + jnp.sum(
        (finished & info['episode_success']).astype(jnp.int32))
    env_state, evaluation = step_with_evaluation(agent, step_env, env_state,
                                                 jnp.clip(action, -1.0, 1.0), state.evaluation)

    is_ready = replay_lib.ready(replay, length, min_steps)
    credit = state.credit + jnp.where(is_ready, per_iter, 0.0)
    agent_state, nonfinite = state.agent, state.nonfinite
    if fused:
      todo = jnp.where(is_ready, jnp.floor(credit), 0.0).astype(jnp.int32)
      agent_state, replay, _, sums, nonfinite = jax.lax.fori_loop(
          0, todo, lambda i, c: one_update(c), (agent_state, replay, k_upd, sums, nonfinite))
      credit = credit - todo.astype(jnp.float32)
    state = TrainState(agent_state, replay, env_state, policy_carry, rng, credit,
                       state.agent_steps + t.num_envs, nonfinite, evaluation)
    return (state, sums), None

  def train_step(state: TrainState):
    (state, sums), _ = jax.lax.scan(iteration, (state, zero_sums()), None, length=iterations)
    return state, sums

  return train_step


def due_updates(state: TrainState, cfg) -> int:
  """Updates the host owes after a `fused=False` train step. With a leading seed axis (train.py
  --seeds) every seed follows the same schedule, so the first seed's count serves all."""
  ready = lambda r: replay_lib.ready(r, *window(cfg))
  if state.credit.ndim:
    return int(state.credit[0]) if bool(jax.vmap(ready)(state.replay).all()) else 0
  return int(state.credit) if bool(ready(state.replay)) else 0


def _eval_reset(env, num_envs: int, key):
  """(the first states of an evaluation's `num_envs` episodes, the key of its policy steps)."""
  k_reset, k_run = jax.random.split(key)
  return jax.vmap(env.reset)(jax.random.split(k_reset, num_envs)), k_run


def _eval_record(stepped, returns, success, running):
  """An evaluation's (returns, success, running) after one env step: an episode counts up to
  its last step, not in the episode the auto-reset starts after it."""
  returns = returns + jnp.where(running, stepped.reward, 0.0)
  success = jnp.where(running, stepped.info['episode_success'], success)
  return returns, success, running & ~stepped.info['is_last']


def video_frame(env_state):
  """make_evaluate's `record` for an evaluation's video: env 0's observation."""
  return env_state.obs[0]


def make_evaluate(agent: Agent, env, num_envs: int, record=None):
  """(params, key) -> (episode returns [num_envs], successes [num_envs] (bool: the task's
  success at any step; all False for a task without one), `record(env_state)` of the state
  each step acts on, stacked over the steps (e.g. video_frame: [steps, H, W, 3]), or None):
  one full episode per environment with the sampled policy, on separate environments.
  The scan runs the time limit's steps; an episode that ends sooner (a terminal state) counts
  up to its last step, not the episode that the auto-reset starts after it."""
  steps = env.agent_steps_per_episode

  def evaluate(params, key):
    env_state, k_run = _eval_reset(env, num_envs, key)

    def body(carry, k):
      env_state, policy_carry, returns, success, running = carry
      action, policy_carry = agent.policy(params, policy_carry, env_state.obs,
                                          env_state.info['is_first'], k)
      recorded = record(env_state) if record else None
      env_state = jax.vmap(env.step)(env_state, jnp.clip(action, -1.0, 1.0))
      returns, success, running = _eval_record(env_state, returns, success, running)
      return (env_state, policy_carry, returns, success, running), recorded

    zeros = jnp.zeros((num_envs,), jnp.float32)
    init = (env_state, agent.initial_carry(num_envs), zeros, zeros > 0, zeros == 0)
    (_, _, returns, success, _), recorded = jax.lax.scan(body, init,
                                                         jax.random.split(k_run, steps))
    return returns, success, recorded

  return evaluate


def make_eval_start(agent: Agent, env, num_envs: int):
  """(evaluation, params, slot, key) -> evaluation with slot `slot` starting the episodes that
  make_evaluate(...)(params, key) plays: the same resets and per-step keys."""
  steps = env.agent_steps_per_episode

  def start(evaluation: EvalSlots, params, slot, key):
    env_state, k_run = _eval_reset(env, num_envs, key)
    put = lambda tree, new: jax.tree_util.tree_map(lambda a, b: a.at[slot].set(b), tree, new)
    ev = evaluation
    return ev._replace(
        params=put(ev.params, params), env_state=put(ev.env_state, env_state),
        carry=put(ev.carry, agent.initial_carry(num_envs)),
        keys=ev.keys.at[slot].set(jax.random.split(k_run, steps)), t=ev.t.at[slot].set(0),
        returns=ev.returns.at[slot].set(0.0), success=ev.success.at[slot].set(False),
        running=ev.running.at[slot].set(True))

  return start


def _slots_act(agent: Agent, ev: EvalSlots):
  """(actions [S, E, A], policy carries [S, E]): each slot's policy with its own parameters
  and its key of the step it is at, vmapped over the slots."""
  steps = ev.keys.shape[1]

  def act(params, env_state, carry, keys, t):
    return agent.policy(params, carry, env_state.obs, env_state.info['is_first'],
                        keys[jnp.minimum(t, steps - 1)])

  return jax.vmap(act)(ev.params, ev.env_state, ev.carry, ev.keys, ev.t)


def _slots_record(ev: EvalSlots, carry, stepped) -> EvalSlots:
  """The slots after their environments' step (`stepped`, [S, E]): env 0's frame before the
  step kept at each running slot's step (an idle slot writes the scratch frame), sums added."""
  active = ev.running.any(1)
  at = jnp.where(active, ev.t, ev.frames.shape[1] - 1)
  frames = ev.frames.at[jnp.arange(ev.t.shape[0]), at].set(ev.env_state.obs[:, 0])
  returns, success, running = _eval_record(stepped, ev.returns, ev.success, ev.running)
  return ev._replace(env_state=stepped, carry=carry, t=ev.t + active.astype(jnp.int32),
                     returns=returns, success=success, running=running, frames=frames)


def step_with_evaluation(agent: Agent, step_env, env_state, action, evaluation):
  """(env states [N], evaluation) after one step of the N training environments with `action`
  and, where `evaluation` (EvalSlots or None) is given, its S x E environments with each
  slot's policy, all in one call of the vmapped `step_env`."""
  if evaluation is None:
    return step_env(env_state, action), None
  slot_action, carry = _slots_act(agent, evaluation)
  n, lead = action.shape[0], slot_action.shape[:2]
  flat = lambda x: x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])
  both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, flat(b)]), env_state,
                                evaluation.env_state)
  out = step_env(both, jnp.concatenate([action, flat(jnp.clip(slot_action, -1.0, 1.0))]))
  stepped = jax.tree_util.tree_map(lambda x: x[n:].reshape(lead + x.shape[1:]), out)
  return (jax.tree_util.tree_map(lambda x: x[:n], out),
          _slots_record(evaluation, carry, stepped))


def make_eval_drain(agent: Agent, env):
  """evaluation -> evaluation with every running slot played to its episodes' end, its
  environments stepped alone (the run's last evaluation, after its last training call)."""
  step_env = jax.vmap(jax.vmap(env.step))

  def drain(evaluation: EvalSlots) -> EvalSlots:
    def body(ev):
      action, carry = _slots_act(agent, ev)
      return _slots_record(ev, carry, step_env(ev.env_state, jnp.clip(action, -1.0, 1.0)))
    return jax.lax.while_loop(lambda ev: ev.running.any(), body, evaluation)

  return drain


def make_openloop(agent: Agent, cfg, sequences: int = 4):
  """(params, replay, key) -> (true, model) uint8 [n, T, H, W, 3]: Agent.openloop on `n` windows
  drawn from the replay (n = min(sequences, batch_size))."""
  length, _ = window(cfg)
  n = min(sequences, cfg.train.batch_size)

  def openloop(params, replay, key):
    k_sample, k_model = jax.random.split(key)
    env_idx, idx = replay_lib.sample_indices(replay, k_sample, n, length)
    batch = replay_lib.gather(replay, env_idx, idx, cfg.model.classes)
    return agent.openloop(params, batch, k_model, cfg.run.openloop_context)

  return openloop

