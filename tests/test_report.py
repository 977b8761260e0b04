"""report.py and mjx_kandreamer.runs on hand-written logdirs."""

import json
import os

import numpy as np
import pytest

import report
from mjx_kandreamer import runs as runs_lib


def _write_run(folder, name, seed, returns, wall_step_s=360.0, partial_tail=False):
  os.makedirs(folder, exist_ok=True)
  with open(os.path.join(folder, 'config.json'), 'w') as f:
    json.dump({'name': name, 'run': {'seed': seed}}, f)
  with open(os.path.join(folder, 'metrics.jsonl'), 'w') as f:
    for i, ret in enumerate(returns):
      f.write(json.dumps({'env_frames': 1000 * (i + 1), 'perf/wall_s': wall_step_s * (i + 1),
                          'eval/return': ret, 'train/return': ret / 2, 'loss/image': 10.0 - i,
                          'loss/reward': 1.0, 'loss/continue': 0.1, 'loss/policy': -0.5,
                          'loss/value': 2.0, 'perf/fps_policy': 100.0 + i,
                          'perf/fps_train': 25600.0, 'params/total': 10_494_158}) + '\n')
    if partial_tail:
      f.write('{"env_frames": 99')


def test_smooth_is_tensorboards_debiased_ema():
  np.testing.assert_allclose(runs_lib.smooth([2.0, 2.0, 2.0]), [2.0, 2.0, 2.0])
  # By hand: s1 = 0.2*1 / 0.2 = 1; s2 = (0.8*0.2 + 0.2*3) / (1 - 0.64) = 0.76 / 0.36.
  np.testing.assert_allclose(runs_lib.smooth([1.0, 3.0], 0.8), [1.0, 0.76 / 0.36])
  with pytest.raises(ValueError, match='smoothing'):
    runs_lib.smooth([1.0], 1.0)


def test_centred_mean_averages_the_reference_window():
  # Points 10k apart: each mean covers itself and its neighbours within +-10k, the ends one side.
  x = [10_000, 20_000, 30_000, 45_000]
  np.testing.assert_allclose(runs_lib.centred_mean(x, [1.0, 2.0, 6.0, 8.0]),
                             [1.5, 3.0, 4.0, 8.0])


def test_summary_columns(tmp_path):
  _write_run(tmp_path / 'a', 'baseline', 0, [100, 500, 905, 880], partial_tail=True)
  with pytest.warns(UserWarning, match='partial last line'):
    (run,) = runs_lib.find_runs([str(tmp_path / 'a')])
  s = runs_lib.summary(run, 900)
  assert s['run'] == 'baseline (seed 0)' and s['return_key'] == 'eval/return'
  assert s['final_score'] == 880 and s['final_frames'] == 4000
  assert s['frames_to_threshold'] == 3000 and s['hours_to_threshold'] == pytest.approx(0.3)
  assert s['fps_policy'] == pytest.approx(101.5) and s['params'] == 10_494_158
  assert runs_lib.summary(run, 1000)['frames_to_threshold'] is None


def test_report_writes_figures_and_table(tmp_path, capsys):
  _write_run(tmp_path / 'runs' / 'b0', 'baseline', 0, [100, 400, 700])
  _write_run(tmp_path / 'runs' / 'b1', 'baseline', 1, [150, 450, 650])
  _write_run(tmp_path / 'runs' / 'f0', 'fkan_pred', 0, [120, 300, 920])
  out = tmp_path / 'figs'
  assert report.main([str(tmp_path / 'runs'), '--out', str(out)]) == 0
  for name in ('return_vs_frames.png', 'return_vs_hours.png', 'losses.png'):
    with open(out / name, 'rb') as f:
      assert f.read(8) == b'\x89PNG\r\n\x1a\n'
  table = (out / 'table.md').read_text()
  assert '| fkan_pred (seed 0) | 920.0 | 3,000 | 3,000 | 0.30 |' in table
  assert '| baseline (seed 1) | 650.0 | 3,000 | - | - |' in table
  assert 'fkan_pred (seed 0)' in capsys.readouterr().out
  # Table 1's form: per config over seeds (baseline: finals 700 and 650).
  assert '| baseline | 2 | 675.0 +- 25.0 | 0/2 | - | - |' in table
  assert '| fkan_pred | 1 | 920.0 | 1/1 | 3,000 | 0.30 |' in table       # one seed: no +- 0


def test_report_marks_runs_the_sweep_saw_diverge(tmp_path):
  _write_run(tmp_path / 'runs' / 'baseline-seed0', 'baseline', 0, [100, 400])
  _write_run(tmp_path / 'runs' / 'baseline-seed1', 'baseline', 1, [150])
  with open(tmp_path / 'runs' / 'sweep.jsonl', 'w') as f:
    for seed, outcome in ((0, 'finished'), (1, 'diverged (non-finite loss)')):
      f.write(json.dumps({'logdir': str(tmp_path / 'runs' / f'baseline-seed{seed}'),
                          'outcome': outcome}) + '\n')
  out = tmp_path / 'figs'
  assert report.main([str(tmp_path / 'runs'), '--out', str(out)]) == 0
  table = (out / 'table.md').read_text()
  assert '| baseline (seed 1) | 150.0 | 1,000 | - | - | 100.0 | 25,600 | 10,494,158 | diverged (non-finite loss) |' in table
  assert 'finished |' in table


def test_report_names_a_bad_logdir(tmp_path, capsys):
  assert report.main([str(tmp_path / 'missing')]) == 2
  assert 'missing: no such logdir' in capsys.readouterr().err
  (tmp_path / 'empty').mkdir()
  assert report.main([str(tmp_path / 'empty')]) == 2
  assert 'no metrics.jsonl' in capsys.readouterr().err
  _write_run(tmp_path / 'bad', 'baseline', 0, [1, 2])
  with open(tmp_path / 'bad' / 'metrics.jsonl', 'a') as f:
    f.write('garbage\n{"env_frames": 5}\n')
  assert report.main([str(tmp_path / 'bad')]) == 2
  assert 'metrics.jsonl:3: not a JSON line' in capsys.readouterr().err


def test_reference_table_gives_window_means_at_the_official_marks(tmp_path):
  # Evals every 20k frames from 25k, training returns every 10k: the +-10k window around 50k
  # holds the eval at 45k and the training lines at 45k and 55k; the run ends at 125k, so
  # 150k gets no cell and no column.
  os.makedirs(tmp_path / 'r')
  with open(tmp_path / 'r' / 'config.json', 'w') as f:
    json.dump({'name': 'baseline'}, f)
  with open(tmp_path / 'r' / 'metrics.jsonl', 'w') as f:
    for frames in range(25_000, 130_000, 10_000):
      row = {'env_frames': frames, 'train/return': frames / 100}
      if frames % 20_000 == 5_000:
        row['eval/return'] = {25_000: 270.0, 45_000: 425.0, 65_000: 570.0, 85_000: 500.0,
                              105_000: 567.0, 125_000: 593.0}[frames]
      f.write(json.dumps(row) + '\n')
  (run,) = runs_lib.find_runs([str(tmp_path / 'r')])
  table = runs_lib.reference_table([run])
  assert '| DreamerV3 official, 10 seeds: mean +- sd | 418 +- 88 | 639 +- 111 |' in table
  assert '| DreamerV3 official, lowest seed | 196 | 454 |' in table
  assert '| baseline, eval | 425.0 | 567.0 |' in table
  assert '| baseline, train episodes | 500.0 | 1000.0 |' in table
  assert '150k' not in table
  out = tmp_path / 'figs'
  assert report.main([str(tmp_path / 'r'), '--out', str(out)]) == 0
  assert '| baseline, eval | 425.0 | 567.0 |' in (out / 'table.md').read_text()
  assert report.main([str(tmp_path / 'r'), '--out', str(out), '--no-reference']) == 0
  assert '639 +- 111' not in (out / 'table.md').read_text()


def test_official_reference_holds_the_score_files_ten_seeds():
  # The official walker_walk-from-pixels scores (docs/dreamerv3_reference.py): 20k-frame window
  # means of the training episodes, ten seeds; the figures the baseline's goals are set from.
  ref = runs_lib.official()
  assert ref.returns.shape == (10, 98) and np.all(np.isfinite(ref.returns))
  i = ref.at(250_000)
  np.testing.assert_allclose([ref.mean[i], ref.sd[i], ref.low[i]], [897.5, 49.4, 757.5], atol=0.1)
  first = sorted(ref.frames[np.argmax(s >= 900)] for s in ref.returns)
  assert (first[0], np.median(first), first[-1]) == (130_000, 190_000, 330_000)
  with pytest.raises(ValueError, match='no point at 255000'):
    ref.at(255_000)


def test_a_one_point_run_is_drawn_with_markers_on_its_own_axis(tmp_path):
  # The README's smoke run: one eval point at 1,200 frames. Its point is a marker, the axis
  # spans the run (the reference clipped to it), the time axis is in minutes.
  import matplotlib
  matplotlib.use('Agg')
  os.makedirs(tmp_path / 'r')
  with open(tmp_path / 'r' / 'config.json', 'w') as f:
    json.dump({'name': 'smoke'}, f)
  with open(tmp_path / 'r' / 'metrics.jsonl', 'w') as f:
    f.write(json.dumps({'env_frames': 1200, 'eval/return': 26.8, 'perf/wall_s': 146.0}) + '\n')
  (run,) = runs_lib.find_runs([str(tmp_path / 'r')])
  colours = report._colours([run])
  fig, ax = report.return_figure([run], False, 0.8, colours, True)
  assert ax.lines[0].get_marker() == 'o' and ax.get_xlim()[1] <= 1.05 * 1200 + 1e-6
  assert ax.get_ylabel()
  fig, ax = report.return_figure([run], True, 0.8, colours, True)
  assert ax.get_xlabel() == 'minutes (training)' and ax.lines[0].get_marker() == 'o'
  np.testing.assert_allclose(ax.lines[0].get_xdata(), [146.0 / 60])
  assert report.main([str(tmp_path / 'r'), '--out', str(tmp_path / 'figs')]) == 0
  assert '| smoke | 1 | 26.8 | 0/1 |' in (tmp_path / 'figs' / 'table.md').read_text()
