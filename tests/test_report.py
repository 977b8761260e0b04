"""report.py and mjx_kandreamer.runs on hand-written logdirs."""

import dataclasses
import json
import os

import matplotlib
import numpy as np
import pytest
from matplotlib.lines import Line2D
from matplotlib.text import Text

from mjx_kandreamer import report
from mjx_kandreamer import runs as runs_lib

matplotlib.use('Agg')


def _write_run(folder, name, seed, rows, cfg=None, partial_tail=False):
  """A logdir: config.json naming `name` and `seed` (and `cfg`'s keys), and metrics.jsonl of
  `rows`, each with the perf and params keys every line of train.py has."""
  os.makedirs(folder, exist_ok=True)
  with open(os.path.join(folder, 'config.json'), 'w') as f:
    json.dump({'name': name, 'run': {'seed': seed}, **(cfg or {})}, f)
  with open(os.path.join(folder, 'metrics.jsonl'), 'w') as f:
    for row in rows:
      f.write(json.dumps({'perf/wall_s': 6.0 * row['env_frames'] / 1000, 'perf/fps_policy': 170.0,
                          'perf/fps_train': 45_000.0, 'params/total': 10_494_158, **row}) + '\n')
    if partial_tail:
      f.write('{"env_frames": 99')


def _lines(last, step=5_000, **keys):
  """Metric lines every `step` env frames up to `last`, key k holding keys[k](frames)."""
  return [{'env_frames': f, **{k.replace('__', '/'): fn(f) for k, fn in keys.items()}}
          for f in range(step, last + 1, step)]


def _losses(f):
  return {'loss/image': 300.0 - f / 1000, 'loss/reward': 1.0, 'loss/continue': 0.1,
          'loss/policy': -0.5, 'loss/value': 2.0}


def _texts(fig) -> str:
  return ' '.join(t.get_text() for t in fig.findobj(Text))


def _draws(artist, lo, hi) -> bool:
  """Whether the artist puts ink inside the x range [lo, hi]: a marker there, or a line or a
  band of non-zero width crossing it."""
  if isinstance(artist, Line2D):
    x = np.asarray(artist.get_xdata(), np.float64)
    if artist.get_marker() not in (None, 'None', '', ' ') and ((x >= lo) & (x <= hi)).any():
      return True
  else:
    x = np.concatenate([p.vertices[:, 0] for p in artist.get_paths()] or [np.zeros(0)])
  return len(x) > 1 and x.max() > max(lo, x.min()) and x.min() < hi


def _legend_matches_drawing(ax):
  """The legend's entries, asserting each is an artist that draws inside the axes."""
  lo, hi = ax.get_xlim()
  drawn = {a.get_label() for a in ax.lines + ax.collections
           if not a.get_label().startswith('_') and _draws(a, lo, hi)}
  legend = ax.get_legend()
  listed = {t.get_text() for t in legend.get_texts()} if legend else set()
  assert listed == drawn
  return listed


def test_centred_mean_averages_the_reference_window():
  # Points 10k apart: each mean covers itself and its neighbours within +-10k, the ends one side.
  x = [10_000, 20_000, 30_000, 45_000]
  np.testing.assert_allclose(runs_lib.centred_mean(x, [1.0, 2.0, 6.0, 8.0]),
                             [1.5, 3.0, 4.0, 8.0])
  # At other points: 25k sees 20k and 30k; 70k sees nothing.
  np.testing.assert_allclose(runs_lib.centred_mean(x, [1.0, 2.0, 6.0, 8.0], [25_000, 70_000]),
                             [4.0, np.nan])


def test_window_numbers_of_one_run(tmp_path):
  # train/return = frames / 250 every 5k frames to 220k: a symmetric window's mean is the
  # centre's value; 250k is past the run's end, and the one-sided window at 220k averages
  # 210k-220k (860), so 900 is never reached.
  _write_run(tmp_path / 'r', 'baseline', 0, _lines(220_000, train__return=lambda f: f / 250),
             partial_tail=True)
  with pytest.warns(UserWarning, match='partial last line'):
    (run,) = runs_lib.find_runs([str(tmp_path / 'r')])
  assert runs_lib.at_marks(run, 'train/return', report.MARKS) == [400.0, 600.0, 800.0, None]
  assert [runs_lib.frames_to(run, 'train/return', v) for v in (600, 800, 900)] == [
      150_000, 200_000, None]
  assert runs_lib.last_frames(run) == 220_000 and runs_lib.params(run) == 10_494_158
  assert runs_lib.minutes_per_100k(run) == pytest.approx(10.0)   # 6 s per 1k frames
  assert runs_lib.hours_to(run, 'train/return', 800) == pytest.approx(1200 / 3600)
  assert runs_lib.card(run) is None


def test_seed_mean_is_the_mean_of_the_seeds_window_means(tmp_path):
  for seed, last, slope in ((0, 40_000, 100), (1, 30_000, 50)):
    _write_run(tmp_path / 'runs' / f's{seed}', 'baseline', seed,
               _lines(last, 10_000, eval__return=lambda f, s=slope: f / s))
  (entry,) = runs_lib.entries(runs_lib.find_runs([str(tmp_path / 'runs')]))
  frames, mean, sd, have = runs_lib.seed_mean(entry.runs, 'eval/return')
  # s0's window means at 10k-40k: 150, 200, 300, 350; s1's: 300, 400, 500 and at 40k, whose
  # window holds only its 30k line, 600.
  np.testing.assert_allclose(frames, [10_000, 20_000, 30_000, 40_000])
  np.testing.assert_allclose(mean, [225.0, 300.0, 400.0, 475.0])
  np.testing.assert_allclose(sd, [75.0, 100.0, 100.0, 125.0])
  assert have.all()
  # A third seed that stops at 10k: all three share only 10k and 20k (its window there holds
  # its 10k line); with `least` 2 the other two go on.
  _write_run(tmp_path / 'runs' / 's2', 'baseline', 2,
             _lines(10_000, 10_000, eval__return=lambda f: 3 * f / 100))
  (entry,) = runs_lib.entries(runs_lib.find_runs([str(tmp_path / 'runs')]))
  frames, mean, sd, have = runs_lib.seed_mean(entry.runs, 'eval/return')
  np.testing.assert_allclose(frames, [10_000, 20_000])
  np.testing.assert_allclose(mean, [250.0, 300.0])
  frames, mean, sd, have = runs_lib.seed_mean(entry.runs, 'eval/return', least=2)
  np.testing.assert_allclose(frames, [10_000, 20_000, 30_000, 40_000])
  np.testing.assert_allclose(mean, [250.0, 300.0, 400.0, 475.0])
  np.testing.assert_array_equal(have.sum(0), [3, 3, 2, 2])
  # The figure draws both: solid where all three seeds are, dashed where two go on.
  _, axes = report.measure_figure([entry], (('eval/return', 'eval'),),
                                  report.run_colours([entry]), False, False, 'seeds')
  assert _legend_matches_drawing(axes[0, 0]) == {
      f'{entry.label}: mean, band +-1 sd',
      f'{entry.label}: mean of the seeds that got there (dashed)'}


def test_two_runs_of_one_seed_in_two_folders_are_two_entries(tmp_path, monkeypatch):
  # Both are smoke seed 0: labelled by their logdirs, never merged; two distinct seeds of one
  # config in one root are one entry, and the same config in another root is another.
  monkeypatch.chdir(tmp_path)
  for folder in ('runs/a/smoke-seed0', 'runs/b/smoke-seed0'):
    _write_run(folder, 'smoke', 0, _lines(20_000, eval__return=lambda f: f / 100, **{
        'loss__image': lambda f: 10.0}))
  runs = runs_lib.find_runs(['runs'])
  entries = runs_lib.entries(runs)
  assert [e.label for e in entries] == ['runs/a/smoke-seed0', 'runs/b/smoke-seed0']
  fig, axes = report.measure_figure(entries, report.WALKER_KEYS, report.run_colours(entries), False,
                                    True, 'smoke')
  assert {'runs/a/smoke-seed0', 'runs/b/smoke-seed0'} <= _legend_matches_drawing(axes[0, 1])
  assert report.main(['runs', '--out', 'figs']) == 0
  table = open('figs/table.md').read()
  assert '| smoke | runs/a/smoke-seed0 (seed 0) | eval return (separate envs) | - |' in table
  assert '| smoke | runs/b/smoke-seed0 (seed 0) | eval return (separate envs) | - |' in table
  assert 'seeds in' not in table
  _write_run('more/smoke-seed0', 'smoke', 0, _lines(20_000, eval__return=lambda f: 1.0))
  _write_run('more/smoke-seed1', 'smoke', 1, _lines(20_000, eval__return=lambda f: 1.0))
  labels = [e.label for e in runs_lib.entries(runs_lib.find_runs(['runs/a', 'more']))]
  assert labels == ['runs/a/smoke-seed0', 'smoke: 2 seeds in more']


def test_the_legend_lists_only_what_is_drawn(tmp_path):
  # The README's smoke run: one eval at 1,200 frames, before the official file's first point
  # (10k): the reference is not drawn and not listed; the run's point is a marker.
  _write_run(tmp_path / 'smoke', 'smoke', 0, [{'env_frames': 1200, 'eval/return': 26.8}])
  _write_run(tmp_path / 'short', 'baseline', 0, _lines(15_000, train__return=lambda f: f / 100))
  smoke, short = runs_lib.entries(runs_lib.find_runs([str(tmp_path / 'smoke'),
                                                      str(tmp_path / 'short')]))
  colours = report.run_colours([smoke, short])
  fig, axes = report.measure_figure([smoke], report.WALKER_KEYS, colours, False, True, 'smoke')
  assert _legend_matches_drawing(axes[0, 0]) == set()
  assert _legend_matches_drawing(axes[0, 1]) == {smoke.label}
  assert axes[0, 1].get_xlim()[1] <= 1.05 * 1200 + 1e-6
  # A 15k run: the official points at 10k and 20k span its axis, so they are drawn and listed.
  fig, axes = report.measure_figure([short], report.WALKER_KEYS, colours, False, True, 'short')
  assert _legend_matches_drawing(axes[0, 0]) == {
      short.label, 'DreamerV3 official, training episodes: 10-seed mean +- 1 sd',
      'DreamerV3 official: lowest / highest seed'}
  fig, axes = report.measure_figure([smoke], report.WALKER_KEYS, colours, True, True, 'smoke')
  assert axes[0, 1].get_xlabel() == 'training minutes (time in the training calls)'
  np.testing.assert_allclose(axes[0, 1].lines[0].get_xdata(), [1200 * 6.0 / 1000 / 60])
  _legend_matches_drawing(axes[0, 1])


def test_every_smoothed_line_is_the_named_centred_window_mean(tmp_path):
  # Noisy returns: the bold line is the centred +-10k window mean on both the frames and the
  # minutes axis, and every panel says so; no exponential average is drawn.
  noise = np.random.default_rng(0).normal(0, 50, 40)
  rows = _lines(200_000, train__return=lambda f: f / 250 + noise[f // 5000 - 1],
                eval__return=lambda f: f / 200 + noise[-(f // 5000)])
  _write_run(tmp_path / 'r', 'baseline', 0, [{**r, **_losses(r['env_frames'])} for r in rows])
  (entry,) = runs_lib.entries(runs_lib.find_runs([str(tmp_path / 'r')]))
  colours = report.run_colours([entry])
  frames, _, y = runs_lib.series(entry.runs[0], 'train/return')
  for by_time in (False, True):
    fig, axes = report.measure_figure([entry], report.WALKER_KEYS, colours, by_time, True, 't')
    bold = [l for l in axes[0, 0].lines if l.get_label() == entry.label]
    np.testing.assert_allclose(bold[0].get_ydata(), runs_lib.centred_mean(frames, y))
    assert all(report.WINDOW in ax.get_ylabel() for ax in axes.flat)
    assert 'centred' in _texts(fig) and 'EMA' not in _texts(fig)
  fig, axes = report.loss_figure([entry], colours, 't')
  assert all(report.WINDOW in ax.get_ylabel() for ax in axes)
  assert 'centred' in fig.get_suptitle() and 'exponential' not in _texts(fig)


def _baseline_seeds(root):
  """Seed 0: train/return frames / 250, eval frames / 200, to 220k. Seed 1: train frames / 200,
  its metric lines naming its card, its evaluations in the training calls."""
  _write_run(f'{root}/baseline-seed0', 'baseline', 0, _lines(
      220_000, train__return=lambda f: f / 250, eval__return=lambda f: f / 200))
  rows = _lines(220_000, train__return=lambda f: f / 200)
  code = [{'commit': 'a' * 40, 'dirty': False, 'from_env_frames': 0},
          {'commit': 'b' * 40, 'dirty': True, 'from_env_frames': 150_000}]
  _write_run(f'{root}/baseline-seed1', 'baseline', 1,
             [dict(r, **{'perf/card': 'NVIDIA H100 80GB HBM3'}) for r in rows],
             {'code': code, 'impl': {'eval_in_loop': True}})


def test_results_md_holds_table_1_like_with_like(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  _baseline_seeds('runs')
  assert report.main(['runs', '--out', 'docs/figures', '--results', 'docs/RESULTS.md']) == 0
  text = open('docs/RESULTS.md').read()
  official = ('| DreamerV3 official | 10 seeds: mean +- sd | training episodes (sampled) | '
              '638.9 +- 110.7 | 831.1 +- 100.2 | 874.8 +- 63.8 | 897.5 +- 49.4 | 99k +- 21k | '
              '145k +- 53k | 205k +- 62k | 980,000 |')
  assert official in text
  train = ('| baseline | baseline: 2 seeds in runs: mean +- sd | '
           'training-episode return (sampled actions) |')
  assert (f'{train} 450.0 +- 50.0 | 675.0 +- 75.0 | 900.0 +- 100.0 | - | 135k +- 15k | '
          '180k +- 20k | 180k (reached by 1 of 2 seeds) | 220,000 (short of 250k) |') in text
  assert ('| baseline | runs/baseline-seed0 (seed 0) | eval return (separate envs) | 500.0 | 750.0 | '
          '1000.0 | - | 120k | 160k | 180k | 220,000 (short of 250k) |') in text
  # Timings of runs on different cards (one not recorded) are not pooled: given card by card.
  mixed = lambda seed1, seed0: (f'{seed0} (card not recorded: 1 seed); '
                                f'{seed1} (NVIDIA H100 80GB HBM3: 1 seed)')
  # Each run names its code (config.json's `code`): a resume on other code from its frames.
  seed1_code = 'aaaaaaa, then bbbbbbb+edits from 150,000'
  # Each names where its evaluations ran: inside the training calls (counted in its FPS and
  # training time) or as a separate program (a config.json from before impl.eval_in_loop).
  assert ('| baseline | baseline: 2 seeds in runs: mean +- sd | '
          f'{mixed("170.0", "170.0")} | {mixed("45,000", "45,000")} | '
          'NVIDIA H100 80GB HBM3, card not recorded | '
          f'{seed1_code}; not recorded | in the calls, separate program | '
          f'{mixed("10.00", "10.00")} | - | 10,494,158 |') in text
  assert ('| baseline | runs/baseline-seed1 (seed 1) | 170.0 | 45,000 | NVIDIA H100 80GB HBM3 | '
          f'{seed1_code} | in the calls | 10.00 | - | 10,494,158 |') in text
  assert ('| baseline | runs/baseline-seed0 (seed 0) | 170.0 | 45,000 | card not recorded | '
          'not recorded | separate program | 10.00 | - | 10,494,158 |') in text
  assert ('| Baseline (baseline: 2 seeds in runs) | 977 | 900.0 +- 100.0 at 200k | 62 | '
          f'{mixed("170.0", "170.0")} | 15.9k | {mixed("45,000", "45,000")} | ~250k | '
          '180k (reached by 1 of 2 seeds) | ~1.1 h | '
          f'{mixed("0.30 h", "not reached")} | 10.49M | 10,494,158 |') in text
  assert '| KAN-Vis. (kan_vis) | 940 | not run |' in text and 'ours stop at 250k' in text
  # Baseline alone draws every run: its group links the figures of every run.
  assert '![baseline: return_vs_frames.png](figures/return_vs_frames.png)' in text
  assert sorted(os.listdir('docs/figures')) == ['losses.png', 'return_vs_frames.png',
                                                'return_vs_hours.png']
  assert 'No run here has a kan_functions.jsonl.' in text and 'but no kan_functions' not in text
  assert 'No MetaWorld Reach run here.' in text


def test_an_evaluation_line_counts_at_its_parameters_frames(tmp_path):
  # impl.eval_in_loop writes an evaluation when its episodes end, in a line of its own that
  # names the frames of its parameters: it is read there, its hours interpolated.
  rows = _lines(20_000, train__return=lambda f: f / 200)
  rows.insert(3, {'env_frames': 15_000, 'eval/env_frames': 10_000, 'eval/return': 7.0})
  rows.append({'env_frames': 20_000, 'eval/env_frames': 20_000, 'eval/return': 9.0})
  rows.append({'env_frames': 20_000, 'eval/env_frames': 15_000, 'eval/return': 8.0})
  _write_run(str(tmp_path / 'r'), 'baseline', 0, rows)
  run, = runs_lib.find_runs([str(tmp_path)])
  frames, hours, values = runs_lib.series(run, 'eval/return')
  assert list(frames) == [10_000, 15_000, 20_000] and list(values) == [7.0, 8.0, 9.0]
  np.testing.assert_allclose(hours, np.array([60.0, 90.0, 120.0]) / 3600)   # 6 s per 1k frames
  assert list(runs_lib.series(run, 'train/return')[0]) == [5_000, 10_000, 15_000, 20_000]


def test_timings_pool_over_seeds_only_on_one_recorded_card(tmp_path):
  # Runs on different cards are given card by card, never pooled.
  for seed, card in [(0, 'NVIDIA H200'), (1, 'NVIDIA H200'), (2, 'NVIDIA H100 80GB HBM3')]:
    _write_run(str(tmp_path / f'b{seed}'), 'baseline', seed,
               [dict(r, **{'perf/fps_policy': 180.0 + 10 * seed, 'perf/card': card})
                for r in _lines(20_000, train__return=lambda f: f / 200)])
  runs = runs_lib.find_runs([str(tmp_path)])
  fps = lambda r: runs_lib.median(r, 'perf/fps_policy')
  assert report.timed(runs[:2], fps, '{:.1f}'.format) == '185.0 +- 5.0'
  assert report.timed(runs, fps, '{:.1f}'.format) == (
      '185.0 +- 5.0 (NVIDIA H200: 2 seeds); 200.0 (NVIDIA H100 80GB HBM3: 1 seed)')
  assert report.timed(runs[2:], fps, '{:.1f}'.format) == '200.0'


def test_time_outside_the_calls_is_elapsed_less_training_time_between_lines(tmp_path):
  # Lines at 5k, 10k, 15k: 60 s before the first line's 10 s of calls, 2 s between the next
  # two, 30 s at the last (its drain). A resumed process's clock restarts: no figure then.
  rows = [{'env_frames': f, 'perf/wall_s': w, 'perf/elapsed_s': e}
          for f, w, e in [(5_000, 10.0, 70.0), (10_000, 20.0, 82.0), (15_000, 30.0, 122.0)]]
  rows.insert(2, {'env_frames': 10_000, 'eval/env_frames': 10_000, 'eval/return': 5.0})
  _write_run(str(tmp_path / 'one'), 'baseline', 0, rows)
  _write_run(str(tmp_path / 'resumed'), 'baseline', 1,
             rows[:2] + [{'env_frames': 15_000, 'perf/wall_s': 30.0, 'perf/elapsed_s': 25.0}])
  _write_run(str(tmp_path / 'old'), 'baseline', 2, [{'env_frames': 5_000}])
  one, resumed, old = runs_lib.find_runs([str(tmp_path / n) for n in ('one', 'resumed', 'old')])
  assert runs_lib.time_outside_calls(one) == pytest.approx((122.0, 92.0, 60.0, 30.0))
  assert runs_lib.time_outside_calls(resumed) is None
  assert runs_lib.time_outside_calls(old) is None
  table = report.speed_table(runs_lib.entries([one]))
  assert '| 2.0 (92 / 60 / 30) |' in table
  assert '| 10.00 | - | 10,494,158 |' in report.speed_table(runs_lib.entries([old]))


def test_results_md_keeps_the_reading_section(tmp_path, monkeypatch, capsys):
  monkeypatch.chdir(tmp_path)
  _baseline_seeds('runs')
  args = ['runs', '--out', 'figs', '--results', 'RESULTS.md', '--no-reference']
  assert report.main(args) == 0
  start, end = report.READING
  text = open('RESULTS.md').read()
  assert f'{start}\n{end}' in text and '| DreamerV3 official |' not in text
  reading = f'{start}\nSeed 0 leads the official mean at 100k.\n\n| hand | table |\n{end}'
  with open('RESULTS.md', 'w') as f:
    f.write(text.replace(f'{start}\n{end}', reading).replace('| 977 |', '| edited |'))
  _write_run('runs/fkan_pred-seed0', 'fkan_pred', 0, _lines(50_000, train__return=lambda f: 1.0))
  assert report.main(args) == 0
  text = open('RESULTS.md').read()
  assert reading in text and '| 977 |' in text and 'FKAN-Pred (runs/fkan_pred-seed0)' in text
  # Baseline and fkan_pred: the prediction group is every run, the baseline group its own.
  assert '![prediction: return_vs_frames.png](figs/return_vs_frames.png)' in text
  assert '![baseline: baseline_losses.png](figs/baseline_losses.png)' in text
  with open('RESULTS.md', 'w') as f:
    f.write('# hand-written, no markers\n')
  assert report.main(args) == 2
  assert 'RESULTS.md: needs one <!-- reading -->' in capsys.readouterr().err
  assert open('RESULTS.md').read() == '# hand-written, no markers\n'


def test_metaworld_runs_get_their_own_section(tmp_path, monkeypatch):
  # Success 0 up to 50k (seed 1: 80k), then 1: the window mean at 70k (100k) is the first >= 90%.
  monkeypatch.chdir(tmp_path)
  for seed, switch in ((0, 50_000), (1, 80_000)):
    success = lambda f, s=switch: float(f > s)
    _write_run(f'mw/seed{seed}', 'mw_reach_baseline', seed, _lines(
        150_000, train__success=success, eval__success=success,
        train__return=lambda f: f / 300, eval__return=lambda f: f / 200),
        cfg={'env': {'task': 'metaworld_reach'}})
  (entry,) = runs_lib.entries(runs_lib.find_runs(['mw']))
  assert runs_lib.is_metaworld(entry.runs[0])
  fig, axes = report.measure_figure([entry], report.MW_KEYS, report.run_colours([entry]), False,
                                    False, 'MetaWorld Reach')
  assert axes.shape == (2, 2) and 'DreamerV3' not in _texts(fig)
  for ax in axes.flat:
    assert _legend_matches_drawing(ax) == {f'{entry.label}: mean, band +-1 sd'}
  assert report.main(['mw', '--out', 'figs', '--results', 'RESULTS.md']) == 0
  text = open('RESULTS.md').read()
  assert ('| mw_reach_baseline | mw_reach_baseline: 2 seeds in mw: mean +- sd | '
          'training-episode success rate | 20% +- 20% | 100% | 100% | - | 85k +- 15k | '
          '150,000 (short of 200k) |') in text
  assert ('| mw_reach_baseline | mw/seed1 (seed 1) | eval success rate (separate envs) | 0% | 100% |'
          in text)
  assert 'No walker_walk run here.' in text and 'DreamerV3 official' not in text
  assert sorted(os.listdir('figs')) == ['metaworld_vs_frames.png']


def _kan_line(frames, scale, phi_len=5):
  x = [-2.0, -1.0, 0.0, 1.0, 2.0]
  return {'env_frames': frames, 'layers': {
      'reward/0': {'x': x, 'edges': [[0, 0], [1, 0]],
                   'phi': [[scale * v for v in x][:phi_len], [scale * v * v for v in x]],
                   'output_var': [0.5, 0.25]},
      'continue/0': {'x': x, 'edges': [[3, 1]], 'phi': [[scale] * 5], 'output_var': [1.0]}}}


def test_kan_functions_draw_one_panel_per_edge_light_to_dark(tmp_path, monkeypatch, capsys):
  monkeypatch.chdir(tmp_path)
  _write_run('runs/fkan_pred-seed0', 'fkan_pred', 0, _lines(30_000, train__return=lambda f: 1.0),
             {'model': {'reward': {'kind': 'fastkan'}, 'continue': {'kind': 'fastkan'}}})
  with open('runs/fkan_pred-seed0/kan_functions.jsonl', 'w') as f:
    for frames, scale in ((30_000, 3.0), (10_000, 1.0), (20_000, 2.0)):   # any order
      f.write(json.dumps(_kan_line(frames, scale)) + '\n')
  (run,) = runs_lib.find_runs(['runs'])
  evals = runs_lib.read_kan_functions(run)
  assert [e['env_frames'] for e in evals] == [10_000, 20_000, 30_000]
  fig, axes = report.kan_figure(run, evals)
  panels = [ax for ax in axes.flat if ax.lines]
  assert [ax.get_title() for ax in panels] == [
      'continue/0 edge 3->1', 'reward/0 edge 0->0', 'reward/0 edge 1->0']
  for ax in panels:
    assert len(ax.lines) == 3
    darkness = [1 - np.mean(matplotlib.colors.to_rgb(l.get_color())) for l in ax.lines]
    assert darkness == sorted(darkness) and darkness[0] < darkness[-1]
  # The last evaluation's curve is phi at 30k frames: reward/0's second edge 3 x^2.
  np.testing.assert_allclose(panels[2].lines[-1].get_ydata(), [12.0, 3.0, 0.0, 3.0, 12.0])
  assert 'env frames at the evaluation' in _texts(fig)
  # The caption says what a FastKAN curve is: the RBF branch at the normalised input.
  assert ('Curves: continue, reward (fastkan): the RBF branch sum_k w_k exp(-((u - mu_k)/h)^2) '
          'at the normalised input u = RMSNorm(x)') in _texts(fig)
  assert report.edge_caption(run, ['actor/0']) == (
      'Curves: actor (kind unknown): the curve as logged (config.json names no kind for it).')
  # Where config.json gives the latent sizes, the caption says which inputs are which.
  sized = dataclasses.replace(run, settings={'model': {'reward': {'kind': 'kan'}, 'deter': 2048,
                                           'stoch': 32, 'classes': 16}})
  assert report.edge_caption(sized, ['reward/0']).endswith(
      ' Inputs 0-2047: the deterministic state; 2048-2559: the stochastic state, one-hot (an '
      'edge from one is evaluated at 0 and 1 only).')
  # A run whose config makes a probed module a KAN stack but has no file is named under the
  # figures, with those modules.
  _write_run('runs/kan_pred-seed1', 'kan_pred', 1, _lines(30_000, train__return=lambda f: 1.0),
             {'model': {'reward': {'kind': 'kan'}, 'actor': {'kind': 'mlp'}}})
  assert report.main(['runs', '--out', 'figs', '--results', 'RESULTS.md']) == 0
  assert os.path.isfile('figs/kan_functions_runs_fkan_pred-seed0.png')
  text = open('RESULTS.md').read()
  assert '](figs/kan_functions_runs_fkan_pred-seed0.png)' in text
  assert ('Runs with KAN or FastKAN predictors or actor but no kan_functions.jsonl: '
          'runs/kan_pred-seed1 (reward).') in text
  with open('runs/fkan_pred-seed0/kan_functions.jsonl', 'a') as f:
    f.write(json.dumps(_kan_line(40_000, 4.0, phi_len=4)) + '\n')
  assert report.main(['runs', '--out', 'figs']) == 2
  assert ('kan_functions.jsonl: evaluation 4: layer reward/0: a phi whose length is not that of '
          'x (5)') in capsys.readouterr().err


def test_report_marks_runs_the_sweep_saw_diverge(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  _write_run('runs/baseline-seed0', 'baseline', 0, _lines(10_000, eval__return=lambda f: 1.0))
  _write_run('runs/baseline-seed1', 'baseline', 1, _lines(5_000, eval__return=lambda f: 1.0))
  with open('runs/sweep.jsonl', 'w') as f:
    for seed, outcome in ((0, 'finished'), (1, 'diverged (non-finite loss)')):
      f.write(json.dumps({'logdir': f'runs/baseline-seed{seed}', 'outcome': outcome}) + '\n')
  assert report.main(['runs', '--out', 'figs']) == 0
  table = open('figs/table.md').read()
  assert ('| baseline | runs/baseline-seed1 (seed 1) | 170.0 | 45,000 | card not recorded | '
          'not recorded | separate program | 10.00 | - | 10,494,158 | diverged (non-finite loss) |'
          ) in table
  assert '| baseline | runs/baseline-seed0 (seed 0) | 170.0 | 45,000 |' in table
  assert 'finished |' in table


def test_report_names_a_bad_logdir(tmp_path, capsys):
  assert report.main([str(tmp_path / 'missing')]) == 2
  assert 'missing: no such logdir' in capsys.readouterr().err
  (tmp_path / 'empty').mkdir()
  assert report.main([str(tmp_path / 'empty')]) == 2
  assert 'no metrics.jsonl' in capsys.readouterr().err
  for name, rows, tail, error in (
      ('bad', _lines(10_000), 'garbage\n{"env_frames": 5}\n', 'metrics.jsonl:3: not a JSON line'),
      ('frameless', [{'env_frames': 5}], '{"env_frames": null}\n{"env_frames": 15}\n',
       'metrics.jsonl:2: no numeric env_frames')):
    _write_run(tmp_path / name, 'baseline', 0, rows)
    with open(tmp_path / name / 'metrics.jsonl', 'a') as f:
      f.write(tail)
    assert report.main([str(tmp_path / name)]) == 2
    assert error in capsys.readouterr().err
  _write_run(tmp_path / 'cfg', 'baseline', 0, _lines(10_000))
  with open(tmp_path / 'cfg' / 'config.json', 'w') as f:
    f.write('{"name": ')
  assert report.main([str(tmp_path / 'cfg')]) == 2
  assert 'config.json: not JSON' in capsys.readouterr().err


def test_official_reference_holds_the_score_files_ten_seeds():
  # The official walker_walk-from-pixels scores (docs/dreamerv3_reference.py): 20k-frame window
  # means of the training episodes, ten seeds; the figures the baseline's goals are set from.
  ref = runs_lib.official()
  assert ref.returns.shape == (10, 98) and np.all(np.isfinite(ref.returns))
  i = ref.at(250_000)
  np.testing.assert_allclose([ref.mean[i], ref.sd[i], ref.low[i]], [897.5, 49.4, 757.5], atol=0.1)
  first = sorted(ref.frames_to(900))
  assert (first[0], np.median(first), first[-1]) == (130_000, 190_000, 330_000)
  with pytest.raises(ValueError, match='no point at 255000'):
    ref.at(255_000)


def test_frame_ticks_read_for_short_and_long_runs():
  assert report.k_ticks(250_000) == '250k' and report.k_ticks(0) == '0k'
  assert report.k_ticks(320) == '320' and report.k_ticks(9_600) == '9,600'


def test_a_runs_evaluations_are_named_where_they_ran():
  run = lambda settings: runs_lib.Run('r', 'r', 'baseline', 0, [], settings)
  assert runs_lib.evaluations(run({'impl': {'eval_in_loop': True}})) == 'in the calls'
  assert runs_lib.evaluations(run({'impl': {'eval_in_loop': False}})) == 'separate program'
  assert runs_lib.evaluations(run({})) == 'separate program'       # before impl.eval_in_loop
  assert runs_lib.evaluations(run({'run': {'eval_every': 0},
                                   'impl': {'eval_in_loop': True}})) == 'none'


def test_a_run_stopped_before_the_first_mark_says_where_it_stopped(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  _baseline_seeds('runs')
  _write_run('runs/fkan_vis-seed0', 'fkan_vis', 0,
             _lines(95_000, train__return=lambda f: f / 400, eval__return=lambda f: f / 500))
  assert report.main(['runs', '--out', 'figs', '--results', 'RESULTS.md']) == 0
  text = open('RESULTS.md').read()
  assert ('| fkan_vis | runs/fkan_vis-seed0 (seed 0) | training-episode return (sampled actions) '
          '| - | - | - | - | not reached | not reached | not reached | 95,000 (short of 250k) |'
          ) in text
  assert ('| FKAN-Vis. (runs/fkan_vis-seed0) | 950 | no mark reached (its last line at 95,000 '
          'frames) | 89 | 170.0 |') in text
  # Baseline and vision: the vision group draws every run, so it links the every-run files,
  # and the baseline group gets files of its own.
  assert '![vision: return_vs_frames.png](figs/return_vs_frames.png)' in text
  assert '![baseline: baseline_return_vs_frames.png](figs/baseline_return_vs_frames.png)' in text
  assert sorted(os.listdir('figs')) == sorted(
      f'{group}{name}.png' for group in ('', 'baseline_')
      for name in ('return_vs_frames', 'return_vs_hours', 'losses'))
