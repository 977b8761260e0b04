"""Faults a run must survive, and a new user's first commands: signals at every phase (real
signals to a subprocess), the CPU guard, CLI errors in one line, a quiet `import envs`.
Corrupt checkpoints and resuming: tests/test_train.py and tests/test_checkpoint.py."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

import train
from mjx_kandreamer import preflight

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ['--config', 'smoke', '--set', 'run.log_every=80', '--set', 'run.eval_every=0',
        '--set', 'run.checkpoint_every=80', '--set', 'train.replay_capacity=80']


def _env():
  return dict(os.environ, JAX_PLATFORMS='cpu', PYTHONPATH=ROOT, PYTHONUNBUFFERED='1',
              XLA_FLAGS='--xla_backend_optimization_level=0')


def _start(logdir, *extra):
  # No compilation cache: the signal must find the run compiling.
  return subprocess.Popen([sys.executable, os.path.join(ROOT, 'train.py'), *TINY, '--logdir',
                           logdir, '--compile-cache', 'none', *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, env=_env())


def _wait_for(pred, timeout):
  end = time.time() + timeout
  while time.time() < end:
    if pred():
      return True
    time.sleep(0.2)
  return False


def _metrics(logdir):
  with open(os.path.join(logdir, 'metrics.jsonl')) as f:
    return [json.loads(line) for line in f if line.strip()]


@pytest.mark.parametrize('phase', ['compiling', 'between calls'])
def test_a_signal_stops_the_run_cleanly(tmp_path, phase):
  # While compiling: within seconds, nothing saved, no run left behind. Between calls (after
  # the first metric line): a checkpoint at the frames reached, exit 130 / 143.
  logdir = str(tmp_path / 'run')
  proc = _start(logdir, '--steps', '100000')
  if phase == 'compiling':
    assert _wait_for(lambda: os.path.exists(os.path.join(logdir, 'run_state.json')), 240)
    time.sleep(2)
    sig, status = signal.SIGTERM, 143
  else:
    metrics = os.path.join(logdir, 'metrics.jsonl')
    assert _wait_for(lambda: os.path.exists(metrics) and os.path.getsize(metrics) > 0, 600)
    sig, status = signal.SIGINT, 130
  t0 = time.time()
  proc.send_signal(sig)
  out, err = proc.communicate(timeout=300)
  took = time.time() - t0
  assert proc.returncode == status, err[-3000:]
  assert 'Traceback' not in err, err[-3000:]
  if phase == 'compiling':
    assert took < 20, took
    assert re.fullmatch(r'\s*train.py: signal 15 while (initialising|compiling): nothing new '
                        r'saved; no checkpoint yet\s*', err), err
    assert not os.path.exists(os.path.join(logdir, 'run_state.json'))
  else:
    assert 'checkpoint saved at' in err
    frames = preflight.checkpoint_steps(logdir)[-1]
    assert frames == _metrics(logdir)[-1]['env_frames'] and frames % 8 == 0


def test_a_second_signal_quits_at_once(tmp_path):
  # Inside a call (after the first metric line) the first signal waits for the call to end;
  # the second quits without waiting, keeping the last checkpoint.
  logdir = str(tmp_path / 'run')
  proc = _start(logdir, '--steps', '100000')
  metrics = os.path.join(logdir, 'metrics.jsonl')
  assert _wait_for(lambda: os.path.exists(metrics) and os.path.getsize(metrics) > 0, 600)
  proc.send_signal(signal.SIGINT)
  time.sleep(0.5)
  t0 = time.time()
  proc.send_signal(signal.SIGINT)
  _, err = proc.communicate(timeout=120)
  assert proc.returncode == 130, err[-2000:]
  assert 'stopping after the current call' in err and 'Traceback' not in err, err[-2000:]
  assert 'quitting now; the last checkpoint is kept' in err or 'checkpoint saved at' in err
  assert time.time() - t0 < 5 or 'checkpoint saved at' in err


def test_a_stopped_run_exits_without_the_teardown_where_a_signal_would_kill_it(tmp_path):
  # The interpreter's teardown puts the default SIGINT action back; after a stop the process
  # ends before it (no atexit hook runs), with the stop's status, and a run that was not
  # stopped ends as usual.
  mark = tmp_path / 'teardown_ran'
  child = ('import atexit, os, signal, sys\n'
           'from mjx_kandreamer import stopping\n'
           f'atexit.register(lambda: open({str(mark)!r}, "w").close())\n'
           'stop = stopping.Stop()\n'
           'if sys.argv[1] == "stop": os.kill(os.getpid(), signal.SIGINT)\n'
           'stopping.exit_process(stop.status if stop.signum else 0, stop)\n')
  for arg, status, teardown in (('stop', 130, False), ('run', 0, True)):
    out = subprocess.run([sys.executable, '-c', child, arg], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=ROOT), timeout=60)
    assert out.returncode == status, out.stderr
    assert mark.exists() == teardown, arg
    if arg == 'stop':
      assert 'signal 2: stopping after the current call' in out.stderr


def test_the_cpu_guard_asks_for_a_flag_before_allocating(tmp_path, capsys):
  logdir = str(tmp_path / 'base')
  assert train.main(['--config', 'baseline', '--logdir', logdir]) == 2
  err = capsys.readouterr().err
  assert 'no GPU found' in err and '--allow-cpu' in err and err.count('\n') == 1
  assert not os.path.exists(logdir)
  assert train.main(['--config', 'smoke', '--set', 'train.replay_capacity=100_000_000', '--set',
                     'run.steps=1_000_000_000', '--allow-cpu', '--logdir', logdir]) == 2
  assert 'the replay needs' in capsys.readouterr().err and not os.path.exists(logdir)


def test_cli_errors_are_one_line_and_exit_2(tmp_path):
  out = subprocess.run([sys.executable, '-m', 'envs.collect', '--out', '/proc/x/y.npz',
                        '--steps', '2', '--num-envs', '2'], capture_output=True, text=True,
                       env=_env(), cwd=ROOT, timeout=600)
  assert out.returncode == 2 and out.stderr.count('\n') == 1 and '/proc/x/y.npz' in out.stderr, out.stderr
  out = subprocess.run([sys.executable, os.path.join(ROOT, 'train.py'), '--config', 'smoke',
                        '--logdir', '/proc/x'], capture_output=True, text=True, env=_env(),
                       timeout=600)
  assert out.returncode == 2 and 'not writable' in out.stderr, out.stderr[-2000:]


def test_importing_envs_prints_nothing():
  out = subprocess.run([sys.executable, '-c', 'import envs'], capture_output=True, text=True,
                       env=_env(), cwd=ROOT, timeout=300)
  assert out.returncode == 0 and out.stdout == '', out.stdout
  assert 'warp' not in out.stderr, out.stderr


def test_importing_envs_sets_xlas_cpu_flag_and_keeps_the_users_own():
  # XLA:CPU's fusion emitters make MJX kinematics of the Sawyer ~300x slower: `import envs`
  # turns them off unless XLA_FLAGS names the flag, keeps the user's other flags, and knows
  # when a JAX backend started first (the flag then comes too late).
  def flags(xla_flags, code='import os, envs; print(os.environ["XLA_FLAGS"], envs.CPU_FLAG_SET)'):
    env = dict(_env(), XLA_FLAGS=xla_flags) if xla_flags is not None else {
        k: v for k, v in _env().items() if k != 'XLA_FLAGS'}
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip()
  assert flags(None) == '--xla_cpu_use_fusion_emitters=false True'
  assert flags('--xla_backend_optimization_level=0') == (
      '--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false True')
  assert flags('--xla_cpu_use_fusion_emitters=true') == '--xla_cpu_use_fusion_emitters=true False'
  late = 'import jax; jax.numpy.ones(1).block_until_ready(); import envs; print(envs.CPU_FLAG_SET)'
  assert flags(None, late) == 'False'
  # jaxlib 0.11 dropped the flag and XLA aborts the process on an unknown one: none is added.
  new_jaxlib = ('import importlib.metadata as m; m.version = lambda name: "0.11.2"; '
                'import os, envs; print(os.environ["XLA_FLAGS"], envs.CPU_FLAG_SET)')
  assert flags('--xla_backend_optimization_level=0', new_jaxlib) == (
      '--xla_backend_optimization_level=0 False')


def test_the_cpu_flag_is_set_only_for_the_jaxlib_versions_that_know_it():
  import envs
  assert [envs.jaxlib_knows_cpu_flag(v) for v in ('0.9.1', '0.10.2', '0.10.10.dev1')] == [True] * 3
  assert [envs.jaxlib_knows_cpu_flag(v) for v in ('0.11.0', '0.11.2', '1.0.0')] == [False] * 3
