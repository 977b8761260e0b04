"""sweep.py: the plan (skip finished, resume checkpointed, start the rest) and its bookkeeping."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from mjx_kandreamer import config, sweep


def _fake_run(logdir, frames, checkpoint=False):
  os.makedirs(logdir, exist_ok=True)
  with open(os.path.join(logdir, 'metrics.jsonl'), 'w') as f:
    f.write(json.dumps({'env_frames': frames}) + '\n{"env_fra')      # a partial last line
  if checkpoint:
    os.makedirs(os.path.join(logdir, 'checkpoints', str(frames)))


def test_plan_skips_resumes_and_starts(tmp_path):
  root = str(tmp_path)
  _fake_run(os.path.join(root, 'baseline-seed0'), 1000, checkpoint=True)   # finished
  _fake_run(os.path.join(root, 'baseline-seed1'), 400, checkpoint=True)    # cut short
  _fake_run(os.path.join(root, 'fkan_pred-seed0'), 0)                      # never checkpointed
  entries = sweep.plan(['baseline', 'fkan_pred'], [0, 1], 1000, root, together=False)
  assert [(os.path.basename(e['logdir']), e['action']) for e in entries] == [
      ('baseline-seed0', 'skip'), ('baseline-seed1', 'resume'),
      ('fkan_pred-seed0', 'start'), ('fkan_pred-seed1', 'start')]
  assert entries[1]['args'][-1] == '--resume' and '--seed' in entries[1]['args']
  together = sweep.plan(['kan_ac'], [3, 4, 5], 1000, root)       # the default: one program
  assert len(together) == 1 and together[0]['logdir'].endswith('kan_ac-seeds3-3')
  assert together[0]['args'][-2:] == ['--seeds', '3']
  assert sweep.plan(['kan_ac'], [4], 1000, root)[0]['logdir'].endswith('kan_ac-seed4')
  with pytest.raises(ValueError, match='consecutive'):
    sweep.plan(['kan_ac'], [0, 2], 1000, root)


def test_sweep_records_outcomes_and_goes_on_after_a_failure(tmp_path, capsys):
  calls = []
  def runner(cmd):
    calls.append(cmd)
    return {0: 3, 1: 0}[len(calls) - 1]                 # first run diverges, second finishes
  root = str(tmp_path / 'sw')
  code = sweep.main(['--configs', 'smoke', '--seeds', '0', '1', '--steps', '80', '--root', root,
                     '--separate', '--set', 'run.eval_every=0'], runner=runner)
  assert code == 1 and len(calls) == 2
  assert calls[0][-2:] == ['--set', 'run.eval_every=0']
  with open(os.path.join(root, 'sweep.jsonl')) as f:
    rows = [json.loads(l) for l in f]
  assert [r['outcome'] for r in rows] == ['diverged (non-finite loss)', 'finished']
  assert rows[0]['seeds'] == [0] and rows[1]['logdir'].endswith('smoke-seed1')


def test_bad_config_fails_before_any_run(tmp_path, capsys):
  runner = lambda cmd: pytest.fail('nothing may run')
  assert sweep.main(['--configs', 'smoke', 'nonexistent', '--steps', '80', '--root',
                     str(tmp_path)], runner=runner) == 2
  assert 'nonexistent' in capsys.readouterr().err
  assert sweep.main(['--configs', 'smoke', '--steps', '80', '--root', str(tmp_path),
                     '--set', 'train.batch_sise=2'], runner=runner) == 2
  assert 'batch_sise' in capsys.readouterr().err


def test_dry_run_gives_each_runs_expected_frames_at_the_measured_fps(tmp_path, capsys):
  # Measured: baseline at 100 FPS(Pol.) (median, the first line left out) on a named card.
  measured = tmp_path / 'measured' / 'baseline-seed0'
  os.makedirs(measured)
  (measured / 'config.json').write_text(json.dumps({'name': 'baseline', 'run': {'seed': 0}}))
  rows = [{'env_frames': 5000 * i, 'perf/fps_policy': fps, 'perf/card': 'H100'}
          for i, fps in enumerate([10.0, 90.0, 100.0, 110.0], 1)]
  (measured / 'metrics.jsonl').write_text(''.join(json.dumps(r) + '\n' for r in rows))
  root = str(tmp_path / 'sw')
  assert sweep.main(['--configs', 'baseline', 'smoke', '--seeds', '0', '--steps', '60000',
                     '--root', root, '--dry-run', '--minutes', '16', '--fps-from',
                     str(tmp_path / 'measured'), '--startup-min', '2']) == 0
  out = capsys.readouterr().out
  # 60k frames at 100 FPS: 10 min + 2 to start; the second run has 4 of its 12 minutes left.
  assert ('baseline-seed0: 100 FPS(Pol.) on H100: 12.0 min to 60,000 frames; reaches 60,000 '
          'frames (training calls only: evaluations and checkpoints add to it)') in out
  assert ("smoke-seed0: 100 FPS(Pol.) (baseline's FPS: none measured for it) on H100: 12.0 min to "
          '60,000 frames; reaches 12,000 frames (short)') in out
  assert not os.path.exists(root)
  # Three seeds in one program: each gets a third of one run's rate, a lower bound.
  assert sweep.main(['--configs', 'baseline', '--seeds', '0', '1', '2', '--steps', '60000',
                     '--root', root, '--dry-run', '--minutes', '16', '--fps-from',
                     str(tmp_path / 'measured'), '--startup-min', '2']) == 0
  assert ('baseline-seeds0-3: 33 FPS(Pol.) per seed (one run\'s / 3: at least) on H100: 32.0 min'
          in capsys.readouterr().out)
  # Lines that log perf/elapsed_s give the rate over the run's elapsed time instead: 5k frames
  # per 100 s, the pair across a resume (its clock restarts at 30 s) left out.
  rows = [dict(r, **{'perf/elapsed_s': t}) for r, t in zip(rows, [60.0, 160.0, 30.0, 130.0])]
  (measured / 'metrics.jsonl').write_text(''.join(json.dumps(r) + '\n' for r in rows))
  assert sweep.main(['--configs', 'baseline', '--seeds', '0', '--steps', '60000', '--root', root,
                     '--dry-run', '--minutes', '16', '--fps-from', str(tmp_path / 'measured'),
                     '--startup-min', '2']) == 0
  assert ('baseline-seed0: 50 env frames/s of elapsed time on H100: 22.0 min to 60,000 frames; '
          'reaches 42,000 frames (short)') in capsys.readouterr().out
  # Runs on two cards never pool: H100 and H200 two runs each, the tie to the card named first
  # (H100: the median of 50 and 40, where all four would give 275); a run that records no card
  # counts only where none records one.
  for name, card, rate in (('baseline-seed1', 'H100', 40.0), ('baseline-seed2', 'H200', 500.0),
                           ('baseline-seed3', 'H200', 600.0), ('baseline-seed4', None, 5.0)):
    os.makedirs(tmp_path / 'measured' / name)
    (tmp_path / 'measured' / name / 'config.json').write_text(
        json.dumps({'name': 'baseline', 'run': {'seed': int(name[-1])}}))
    lines = [{'env_frames': 5000 * i, 'perf/elapsed_s': 5000 * i / rate, 'perf/fps_policy': rate,
              **({'perf/card': card} if card else {})} for i in (1, 2)]
    (tmp_path / 'measured' / name / 'metrics.jsonl').write_text(
        ''.join(json.dumps(r) + '\n' for r in lines))
  assert sweep.measured_fps(str(tmp_path / 'measured'))['baseline'] == (45.0, 'H100', True)
  # A tie of one run per card goes to the card whose run logs elapsed time, though named second.
  tie = tmp_path / 'tie'
  for name, card, rows in (('baseline-seed0', 'H200', [{'perf/fps_policy': 90.0}] * 3),
                           ('baseline-seed1', 'H100', [{'perf/elapsed_s': 100.0 * i}
                                                       for i in (1, 2, 3)])):
    os.makedirs(tie / name)
    (tie / name / 'config.json').write_text(json.dumps({'name': 'baseline',
                                                        'run': {'seed': int(name[-1])}}))
    (tie / name / 'metrics.jsonl').write_text(''.join(
        json.dumps({'env_frames': 5000 * i, 'perf/card': card, **r}) + '\n'
        for i, r in enumerate(rows, 1)))
  assert sweep.measured_fps(str(tie))['baseline'] == (50.0, 'H100', True)


def test_a_configs_seeds_train_in_one_program_and_a_user_stop_ends_the_sweep(tmp_path):
  calls = []
  def runner(cmd):
    calls.append(cmd)
    return 0
  root = str(tmp_path / 'sw')
  assert sweep.main(['--configs', 'smoke', 'baseline', '--seeds', '0', '1', '2', '--steps', '80',
                     '--root', root], runner=runner) == 0
  assert [c[c.index('--seeds') + 1] for c in calls] == ['3', '3']
  with open(os.path.join(root, 'sweep.jsonl')) as f:
    assert [json.loads(l)['seeds'] for l in f] == [[0, 1, 2]] * 2
  stops = []
  def stopped(cmd):                      # the first run is stopped by the user: no more start
    stops.append(cmd)
    return 130
  assert sweep.main(['--configs', 'smoke', '--seeds', '3', '4', '--steps', '80', '--root', root,
                     '--separate'], runner=stopped) == 1 and len(stops) == 1


# The terminal's Ctrl-C (SIGINT to the whole foreground group), a kill of the sweep (SIGTERM),
# and the terminal closing (SIGHUP to the group): the run gets SIGINT / SIGTERM once.
@pytest.mark.parametrize('sig, to_run, status', [
    (signal.SIGINT, signal.SIGINT, 130), (signal.SIGTERM, signal.SIGTERM, 143),
    (signal.SIGHUP, signal.SIGTERM, 143)])
def test_a_signal_reaches_the_run_once_and_the_sweep_waits_for_its_checkpoint(tmp_path, sig,
                                                                            to_run, status):
  # A second signal would quit the run at once, without its checkpoint, and the sweep must
  # wait for the run's own exit instead of killing it.
  got, ready = tmp_path / 'got', tmp_path / 'ready'
  run = ('import signal, sys, time\n'
         'n = []\n'
         f'note = lambda s, _: (n.append(s), open({str(got)!r}, "a").write(f"{{s}}\\n"))\n'
         'for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP): signal.signal(s, note)\n'
         f'open({str(ready)!r}, "w").close()\n'
         'while not n: time.sleep(0.01)\n'
         'time.sleep(1.0)                  # the call in flight and the checkpoint\n'
         'sys.exit(130 if n[0] == signal.SIGINT else 143)\n')
  parent = ('import sys\n'
            'from mjx_kandreamer import sweep\n'
            f'sys.exit(sweep.call_train([sys.executable, "-c", {run!r}]))\n')
  proc = subprocess.Popen([sys.executable, '-c', parent], start_new_session=True, text=True,
                          env=dict(os.environ, PYTHONPATH=sweep.ROOT), stderr=subprocess.PIPE)
  end = time.time() + 60
  while not ready.exists() and time.time() < end:
    time.sleep(0.05)
  (os.kill if sig == signal.SIGTERM else os.killpg)(proc.pid, sig)
  _, err = proc.communicate(timeout=60)
  assert proc.returncode == status, err
  assert got.read_text() == f'{int(to_run)}\n' and 'Traceback' not in err


def test_a_config_without_a_measured_rate_borrows_its_tasks_baselines(tmp_path, capsys):
  # MetaWorld Reach's FastKAN predictor takes mw_reach_baseline's rate, not the walker's.
  names = ['smoke', 'kan_ac', 'mw_reach_fkan_pred', 'mw_reach_baseline']
  assert sweep.task_baselines({n: config.load(n) for n in names}) == {
      'smoke': 'baseline', 'kan_ac': 'baseline', 'mw_reach_fkan_pred': 'mw_reach_baseline',
      'mw_reach_baseline': 'mw_reach_baseline'}
  assert sweep.task_baselines({'smoke': config.load('smoke', ['env.task=metaworld_reach'])}) == {
      'smoke': 'mw_reach_baseline'}
  for name, fps in (('baseline', 100.0), ('mw_reach_baseline', 200.0)):
    run = tmp_path / 'measured' / f'{name}-seed0'
    os.makedirs(run)
    (run / 'config.json').write_text(json.dumps({'name': name, 'run': {'seed': 0}}))
    rows = [{'env_frames': 5000 * i, 'perf/fps_policy': fps, 'perf/card': 'H200'}
            for i in range(1, 4)]
    (run / 'metrics.jsonl').write_text(''.join(json.dumps(r) + '\n' for r in rows))
  assert sweep.main(['--configs', 'mw_reach_fkan_pred', 'fkan_pred', '--seeds', '0', '--steps',
                     '60000', '--root', str(tmp_path / 'sw'), '--dry-run', '--minutes', '30',
                     '--fps-from', str(tmp_path / 'measured'), '--startup-min', '0']) == 0
  out = capsys.readouterr().out
  assert ("mw_reach_fkan_pred-seed0: 200 FPS(Pol.) (mw_reach_baseline's FPS: none measured for "
          'it) on H200: 5.0 min') in out
  assert "fkan_pred-seed0: 100 FPS(Pol.) (baseline's FPS: none measured for it) on H200" in out
