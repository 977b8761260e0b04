"""train.py end to end on the CPU with the smoke config: metrics, checkpoints, resume, --seeds,
two devices against one, the non-finite guard and the bad-input errors."""

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

import train
from mjx_kandreamer import config, preflight, provenance, trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# 10 iterations of 4 envs x action repeat 2 per call; training starts in the second call.
TINY = ['--config', 'smoke', '--set', 'run.log_every=80', '--set', 'run.eval_every=0',
        '--set', 'run.checkpoint_every=80', '--set', 'train.replay_capacity=80']


def _metrics(logdir):
  with open(os.path.join(logdir, 'metrics.jsonl')) as f:
    return [json.loads(line) for line in f]


def _cache(full_run):
  """The compilation cache the full run filled (beside its logdir)."""
  return os.path.join(os.path.dirname(full_run), 'xla_cache')


@contextlib.contextmanager
def _cache_every_program():
  """JAX's persistent cache takes every program meanwhile, not only those compiling in more
  than its threshold (1 s)."""
  import jax
  default = jax.config.jax_persistent_cache_min_compile_time_secs
  jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)
  try:
    yield
  finally:
    jax.config.update('jax_persistent_cache_min_compile_time_secs', default)


@pytest.fixture(scope='module')
def full_run(tmp_path_factory):
  # A program near the threshold (the open-loop report's) would otherwise be left out here and
  # written by a slower resume; with every program cached the resume test can check that
  # nothing is compiled anew.
  logdir = str(tmp_path_factory.mktemp('full') / 'run')
  with _cache_every_program():
    assert train.main(TINY + ['--steps', '240', '--logdir', logdir, '--compile-cache',
                              _cache(logdir)]) == 0
  return logdir


# The tests sharing `full_run` stay on one xdist worker (--dist loadgroup), so it runs once.
@pytest.mark.xdist_group('full_run')
def test_metrics_config_and_checkpoints(full_run):
  rows = _metrics(full_run)
  assert [r['env_frames'] for r in rows] == [80, 160, 240]
  assert rows[-1]['perf/updates'] > 0 and np.isfinite(rows[-1]['loss/total'])
  # The world model learns inside the loop: the image loss falls between the two trained
  # intervals (measured: 539 -> 212).
  assert rows[2]['loss/image'] < 0.8 * rows[1]['loss/image']
  for key in ('loss/image', 'loss/policy', 'loss/value', 'loss/repval', 'ac/retnorm_scale',
              'ac/policy_entropy', 'perf/fps_policy', 'perf/fps_train', 'params/total'):
    assert key in rows[-1], key
  # A line counts the seconds saving checkpoints took before it (a checkpoint every 80 frames).
  saving = [r['perf/checkpoint_s'] for r in rows]
  assert saving[0] == 0 and 0 < saving[1] <= saving[2] < rows[2]['perf/elapsed_s']
  with open(os.path.join(full_run, 'config.json')) as f:
    written = json.load(f)
  assert written['run']['log_every'] == 80
  assert written['code'] == [dict(provenance.code_version(), from_env_frames=0)]   # its commit
  assert sorted(os.listdir(os.path.join(full_run, 'checkpoints'))) == ['160', '240']  # keep 2


@pytest.mark.xdist_group('full_run')
def test_resume_past_a_truncated_checkpoint_reproduces_the_uninterrupted_run(full_run, tmp_path,
                                                                            capsys):
  # The newest checkpoint truncated (its largest file cut to 1000 bytes): the resume moves it
  # aside in one line, restores 160 with the run's own config (no --config), drops the metric
  # line of 240 and retrains it to the uninterrupted run's numbers, writing each line once.
  logdir = str(tmp_path / 'resumed')
  shutil.copytree(full_run, logdir)
  step = os.path.join(logdir, 'checkpoints', '240')
  largest = max((os.path.join(r, f) for r, _, fs in os.walk(step) for f in fs), key=os.path.getsize)
  os.truncate(largest, 1000)
  cached = sorted(os.listdir(_cache(full_run)))
  assert any(name.startswith('jit_train_step-') for name in cached)
  assert train.main(['--logdir', logdir, '--resume', '--compile-cache', _cache(full_run)]) == 0
  assert sorted(os.listdir(_cache(full_run))) == cached      # every program came from the cache
  out = capsys.readouterr()
  assert 'checkpoint: step 240 is corrupt (its files differ from its manifest); moved to' in out.err
  assert 'resumed from checkpoint at 160 env frames (1 metric lines past it dropped)' in out.out
  assert re.search(r'training program loaded from the compilation cache in \d+ s \(\d+ s of it '
                   r'tracing and lowering\)', out.out)
  assert os.path.isdir(os.path.join(logdir, 'checkpoints_corrupt', '240'))
  a, b = _metrics(full_run)[-1], _metrics(logdir)[-1]
  assert [r['env_frames'] for r in _metrics(logdir)] == [80, 160, 240]
  for key in ('loss/total', 'loss/image', 'loss/reward', 'loss/value', 'ac/return'):
    np.testing.assert_allclose(b[key], a[key], rtol=1e-4, err_msg=key)
  assert train.main(['--logdir', logdir, '--resume']) == 0          # now complete: says so
  assert 'is complete (240 env frames of run.steps = 240); nothing to do' in capsys.readouterr().out


@pytest.mark.xdist_group('full_run')
def test_resume_with_another_state_structure_fails_and_changes_nothing(full_run, tmp_path,
                                                                      capsys):
  """A resume whose config gives the state another structure (here a wider reward head)
  stops with a clear error; so does a --config other than the run's own; the run's config,
  metrics and checkpoints stay as they were."""
  logdir = str(tmp_path / 'other')
  shutil.copytree(full_run, logdir)
  before = {name: open(os.path.join(logdir, name)).read() for name in ('config.json', 'metrics.jsonl')}
  assert train.main(['--steps', '320', '--logdir', logdir, '--resume',
                     '--set', 'model.reward.width=48']) == 2
  assert re.search('another structure.*model sizes', capsys.readouterr().err)
  assert train.main(['--config', 'baseline', '--logdir', logdir, '--resume']) == 2
  err = capsys.readouterr().err
  assert '--config baseline differs from the run\'s own config (smoke' in err
  assert 'impl.compute_dtype' in err and err.count('\n') == 1
  for name, text in before.items():
    assert open(os.path.join(logdir, name)).read() == text, name
  assert sorted(os.listdir(os.path.join(logdir, 'checkpoints'))) == ['160', '240']


@pytest.mark.xdist_group('full_run')
def test_a_run_ends_at_its_steps_and_a_longer_resume_grows_the_replay(full_run, tmp_path, capsys):
  # Calls are 10 iterations x 8 frames here: --steps 120 is rounded up to whole calls, said
  # once, and the run stops exactly there. Its replay holds the run (20 steps per env, below
  # train.replay_capacity); a resume to 320 frames grows it to 40 and keeps the data. Off a
  # terminal the progress is one line per metric line.
  logdir, cache = str(tmp_path / 'run'), _cache(full_run)        # its first program is cached
  args = TINY + ['--set', 'train.replay_capacity=1000', '--compile-cache', cache]
  assert train.main(args + ['--steps', '120', '--logdir', logdir]) == 0
  out = capsys.readouterr()
  assert ('run.steps = 120 is not a whole number of calls of 10 iterations x 8 frames: the run '
          'trains 160 env frames') in out.out
  assert 'compiling the training program' in out.out
  assert [r['env_frames'] for r in _metrics(logdir)] == [80, 160]
  assert re.findall(r'(\d+)/160 frames', out.err) == ['80', '160'] and '\r' not in out.err
  state = lambda: json.load(open(os.path.join(logdir, 'run_state.json')))
  assert state()['replay_capacity_per_env'] == 20
  assert train.main(['--logdir', logdir, '--resume', '--steps', '320', '--compile-cache',
                     cache]) == 0
  out = capsys.readouterr()
  assert 'the replay grows from 20 to 40 steps per environment' in out.out
  assert state() == {'replay_capacity_per_env': 40, 'seeds': 1}
  code = json.load(open(os.path.join(logdir, 'config.json')))['code']
  assert len(code) == 1 and code[0]['from_env_frames'] == 0     # the same code all along
  assert [r['env_frames'] for r in _metrics(logdir)] == [80, 160, 240, 320]
  assert all(r['perf/card'] == 'CPU' for r in _metrics(logdir))


@pytest.mark.xdist_group('full_run')
def test_seeds_train_independent_agents_in_one_program(full_run, tmp_path, capsys):
  logdir = str(tmp_path / 'seeds')
  assert train.main(TINY + ['--steps', '160', '--logdir', logdir, '--seeds', '2']) == 0
  single = _metrics(full_run)
  seed0, seed1 = _metrics(os.path.join(logdir, 'seed0')), _metrics(os.path.join(logdir, 'seed1'))
  assert [r['seed'] for r in seed0] == [0, 0] and [r['seed'] for r in seed1] == [1, 1]
  # Seed 0 of the vmapped program is the single-seed run (its convs run once per seed,
  # nets.seed_conv); seed 1 is another agent. Batched products round differently in the last
  # bits, which flips a few sampled latents, as in test_two_devices_match_one: the value loss
  # moves by ~2e-3 relative (measured 1.7e-3).
  for key in ('loss/total', 'loss/image', 'loss/reward', 'loss/value', 'ac/return'):
    np.testing.assert_allclose(seed0[1][key], single[1][key], rtol=5e-3, atol=1e-5, err_msg=key)
  assert abs(seed1[1]['loss/total'] - seed0[1]['loss/total']) > 1e-3 * abs(seed0[1]['loss/total'])
  assert seed0[1]['params/total'] == single[1]['params/total']       # counted once, not per seed
  # A resume must keep the seed count its checkpoints hold.
  assert train.main(TINY + ['--steps', '240', '--logdir', logdir, '--resume', '--seeds', '3']) == 2
  assert 'started with --seeds 2' in capsys.readouterr().err


@pytest.mark.xdist_group('full_run')
def test_two_devices_match_one(full_run, tmp_path):
  logdir = str(tmp_path / 'two')
  env = dict(os.environ, JAX_PLATFORMS='cpu', PYTHONPATH=ROOT,
             XLA_FLAGS='--xla_backend_optimization_level=0 --xla_force_host_platform_device_count=2')
  out = subprocess.run([sys.executable, os.path.join(ROOT, 'train.py'), *TINY, '--steps', '160',
                        '--logdir', logdir], capture_output=True, text=True, env=env, timeout=1200)
  assert out.returncode == 0, out.stderr[-3000:]
  assert 'data-parallel over 2 devices (environments and batch split)' in out.stdout
  single, two = _metrics(full_run), _metrics(logdir)
  assert [r['env_frames'] for r in two] == [80, 160] and two[1]['perf/updates'] > 0
  # The split programs round differently in the last bits, which flips a few of the ~10^6
  # categorical latents sampled per update (argmax of log p + Gumbel noise); the value and
  # continue losses move by ~1e-3 relative (measured 1.3e-3), a wrong split by far more.
  for key in ('loss/total', 'loss/image', 'loss/reward', 'loss/value', 'ac/return'):
    np.testing.assert_allclose(two[1][key], single[1][key], rtol=5e-3, atol=1e-5, err_msg=key)


def test_nonfinite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
  logdir = str(tmp_path / 'nan')
  assert train.main(TINY + ['--steps', '240', '--logdir', logdir, '--set', 'loss.image=nan']) == 3
  assert 'non-finite' in capsys.readouterr().err
  # The first call (no updates yet) was checkpointed; nothing after the bad update was.
  assert os.listdir(os.path.join(logdir, 'checkpoints')) == ['80']


def test_bad_input_fails_before_building(tmp_path, capsys):
  assert train.main(['--config', 'smoke', '--set', 'train.batch_sise=3', '--dry-run']) == 2
  assert "'train.batch_sise'" in capsys.readouterr().err
  assert train.main(['--config', 'smoke', '--set', 'train.replay_capacity=10', '--dry-run']) == 2
  assert 'train.replay_capacity' in capsys.readouterr().err
  assert train.main(['--config', 'smoke', '--set', 'impl.compute_dtype=float16', '--dry-run']) == 2
  assert "impl.compute_dtype: 'float16' is not one of bfloat16, float32" in capsys.readouterr().err
  assert train.main(['--config', 'smoke', '--set', 'model.reward.kind=cnn', '--dry-run']) == 2
  assert "model.reward.kind: 'cnn' is not allowed for reward" in capsys.readouterr().err
  assert train.main(['--config', 'nonexistent', '--dry-run']) == 2
  assert 'known: baseline' in capsys.readouterr().err
  blocker = tmp_path / 'file'
  blocker.write_text('x')
  assert train.main(['--config', 'smoke', '--logdir', str(blocker)]) == 2
  assert 'not a directory' in capsys.readouterr().err
  os.makedirs(tmp_path / 'empty')
  assert train.main(['--config', 'smoke', '--logdir', str(tmp_path / 'empty'), '--resume']) == 2
  assert 'no config.json' in capsys.readouterr().err
  assert train.main(['--config', 'smoke', '--logdir', str(tmp_path / 'none'), '--resume']) == 2
  assert 'no config.json' in capsys.readouterr().err
  assert not os.path.exists(tmp_path / 'none')                     # nothing was created


def test_resume_without_logdir_takes_the_default_logdirs_own_config(tmp_path, monkeypatch,
                                                                   capsys):
  """`--config C --seed N --resume` continues runs/C-seedN with the config.json that run wrote
  (here a wider reward head than smoke.toml's), not with C's TOML."""
  monkeypatch.chdir(tmp_path)
  assert train.main(['--config', 'smoke', '--dry-run']) == 0
  toml_total = json.loads(capsys.readouterr().out.strip().splitlines()[-1])['total']
  run = tmp_path / 'runs' / 'smoke-seed3'
  run.mkdir(parents=True)
  (run / 'config.json').write_text(config.to_json(config.load('smoke', ['model.reward.width=48',
                                                                       'run.seed=3'])))
  assert train.main(['--config', 'smoke', '--seed', '3', '--resume', '--dry-run']) == 0
  total = json.loads(capsys.readouterr().out.strip().splitlines()[-1])['total']
  assert total > toml_total
  assert train.main(['--config', 'smoke', '--resume', '--dry-run']) == 2     # runs/smoke-seed0
  assert 'no config.json in runs/smoke-seed0' in capsys.readouterr().err


def test_a_start_that_fails_while_building_leaves_no_logdir(tmp_path, monkeypatch):
  def broken(*args, **kwargs):
    raise RuntimeError('the model failed to build')
  monkeypatch.setattr(trainer, 'Agent', broken)
  with pytest.raises(RuntimeError, match='failed to build'):
    train.main(['--config', 'smoke', '--logdir', str(tmp_path / 'run')])
  assert not os.path.exists(tmp_path / 'run')


@pytest.mark.xdist_group('full_run')
def test_existing_run_needs_resume(full_run, capsys):
  assert train.main(TINY + ['--logdir', full_run]) == 2
  assert 'pass --resume' in capsys.readouterr().err


def test_dry_run_prints_the_json_line(capsys):
  assert train.main(['--config', 'fkan_pred', '--dry-run']) == 0
  line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert line['config'] == 'fkan_pred' and line['total'] == sum(line['modules'].values())
  assert line['total'] == 10_512_138


def test_cpu_estimate_counts_the_runs_updates():
  from mjx_kandreamer import config
  from mjx_kandreamer.agent import Agent
  cfg = config.load('smoke')                    # 1200 frames / (4 envs x 2) x 2 updates each
  seconds, text = preflight.cpu_estimate(cfg, Agent(cfg, 6), seeds=2)
  assert text.startswith('600 updates x ') and 'lower bound' in text and seconds > 0
  gflop = float(text.split(' x ')[1].split(' GFLOP')[0])
  assert gflop > 0.1


@pytest.mark.xdist_group('full_run')
def test_a_signal_in_the_last_call_still_finishes_the_run(full_run, tmp_path, monkeypatch,
                                                          capsys):
  # The signal comes while the last call runs: the run evaluates, checkpoints and exits 0,
  # complete; it never leaves a "complete" run without its last evaluation. With
  # impl.eval_in_loop that evaluation starts after the last call and is drained: its own line.
  import signal
  from mjx_kandreamer import trainer
  calls = []
  real = trainer.run_calls
  def run_calls(programs, cfg, state, iterations, stop):
    calls.append(iterations)
    if len(calls) == 2:
      stop.signum = signal.SIGTERM
    return real(programs, cfg, state, iterations, stop)
  monkeypatch.setattr(trainer, 'run_calls', run_calls)
  # The in-loop evaluation's programs compile in the background while the run trains: this
  # thread compiles (or loads) neither the slot's start nor the last line's drain.
  import threading
  import jax
  here = []
  def note(event, seconds, fun_name='', **_):
    if (event == '/jax/core/compile/backend_compile_duration'
        and threading.current_thread() is threading.main_thread()):
      here.append(fun_name)
  jax.monitoring.register_event_duration_secs_listener(note)
  logdir = str(tmp_path / 'run')
  # run.eval_every past the run's end: its one evaluation is the last line's, in one slot
  # (two would be stepped, one idle, through the 500-step drain).
  args = TINY[:4] + ['--set', 'run.eval_every=4000', '--set', 'run.video_every=1',
                     '--set', 'impl.eval_in_loop=true'] + TINY[6:]
  try:
    assert train.main(args + ['--steps', '160', '--logdir', logdir, '--compile-cache',
                              _cache(full_run)]) == 0
  finally:
    jax.monitoring.unregister_event_duration_listener(note)
  assert not {'jit(start)', 'jit(drain)'} & set(here), here
  assert 'came in the last call: the run finished' in capsys.readouterr().err
  rows = _metrics(logdir)
  assert [r['env_frames'] for r in rows] == [80, 160, 160] and 'eval/return' not in rows[1]
  assert rows[2]['eval/env_frames'] == 160 and np.isfinite(rows[2]['eval/return'])
  assert sorted(os.listdir(os.path.join(logdir, 'videos'))) == [
      'eval_000000160.gif', 'openloop_000000160.gif']
  assert train.main(['--logdir', logdir, '--resume']) == 0
  assert 'is complete' in capsys.readouterr().out


@pytest.mark.xdist_group('full_run')
def test_a_time_budget_ends_the_run_as_its_last_line_would(full_run, tmp_path, capsys):
  # --minutes spent before the first line: that line is the last (a run trains at least one),
  # checkpointed as a run's last line is (its evaluations too: the last-call test above), and
  # the run exits 4 short of --steps (the full run's programs, from the cache). A budget that
  # is not positive is refused before anything is made.
  # The run after the last-call test's (another program) in this process: it loads the full
  # run's programs, as a new process does (the driver clears JAX's in-memory caches first).
  logdir, cached = str(tmp_path / 'run'), sorted(os.listdir(_cache(full_run)))
  assert train.main(TINY + ['--steps', '320', '--minutes', '0.001', '--logdir', logdir,
                            '--compile-cache', _cache(full_run)]) == 4
  assert sorted(os.listdir(_cache(full_run))) == cached
  out = capsys.readouterr().out
  assert ('stopped at the time budget (--minutes): 80 of 320 env frames' in out
          and '--resume continues it' in out)
  assert [r['env_frames'] for r in _metrics(logdir)] == [80]
  assert preflight.checkpoint_steps(logdir) == [80]
  other = str(tmp_path / 'other')
  assert train.main(TINY + ['--minutes', '0', '--logdir', other]) == 2
  assert '--minutes 0.0: must be > 0' in capsys.readouterr().err and not os.path.exists(other)


def test_the_compile_cache_choice_holds_after_an_earlier_compile(tmp_path):
  # JAX opens its cache at the first compile; the driver's choice must still take effect in a
  # process that compiled before (a second train.main, a test after another).
  import jax
  import jax.numpy as jnp
  try:
    with _cache_every_program():
      for i, folder in enumerate(['first', 'second']):
        preflight.configure_compile_cache(str(tmp_path / folder))
        jax.jit(lambda x, i=i: x * (i + 2.5) + jnp.sin(x))(np.arange(7.0 + i)).block_until_ready()
        assert os.listdir(tmp_path / folder), folder
      written = sorted(os.listdir(tmp_path / 'second'))
      preflight.configure_compile_cache('none')
      jax.jit(lambda x: x - 1.25)(np.arange(5.0)).block_until_ready()
      assert sorted(os.listdir(tmp_path / 'second')) == written
  finally:
    preflight.configure_compile_cache(None)


def test_a_background_compile_given_another_future_starts_after_it():
  # The programs other than the training program trace only once it is compiled: tracing
  # holds the GIL, so beside them the training program's own tracing takes longer.
  import concurrent.futures
  import jax
  traced = []
  def double(x):
    traced.append('traced')
    return 2 * x
  first = concurrent.futures.Future()
  future = trainer.compile_in_background(jax.jit(double), np.arange(3.0), after=first)
  with pytest.raises(concurrent.futures.TimeoutError):
    future.result(timeout=0.5)
  assert traced == []
  first.set_result(None)
  compiled, cached, lower_s = future.result(timeout=60)
  assert traced == ['traced'] and lower_s >= 0
  np.testing.assert_array_equal(compiled(np.arange(3.0)), [0.0, 2.0, 4.0])


def test_a_run_too_short_to_train_says_so():
  from mjx_kandreamer import config
  cfg = config.load('smoke', ['run.steps=100'])
  assert preflight.first_update_frames(cfg) == 136          # 17 steps per env (T + K) x 8 frames
  assert preflight.training_note(cfg) == (
      'the run ends at 120 env frames, before the replay can feed its first update (at 136): it '
      'collects and trains nothing; raise run.steps')
  assert preflight.training_note(config.load('smoke')) is None


def test_calls_cut_small_by_the_metric_line_say_so():
  assert preflight.call_note(config.load('baseline')) is None      # 156 iterations: calls of 13
  cfg = config.load('baseline', ['run.log_every=5024'])           # 157, a prime: calls of 1
  assert preflight.call_iterations(cfg) == 1
  assert preflight.call_note(cfg) == (
      'a metric line of 157 iterations (run.log_every / (train.num_envs x env.action_repeat)) '
      'runs in calls of only 1 iterations (impl.call_iterations = 16): a run.log_every whose '
      'iteration count has a divisor near 16 is faster')
  assert preflight.call_note(config.load('smoke')) is None         # 25: calls of 5
