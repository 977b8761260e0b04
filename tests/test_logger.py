"""The metric lines and the progress line: what they say, and the ETA's wall-clock rate."""

import json
import os

from mjx_kandreamer import logger


def test_progress_line_eta_counts_wall_time_since_the_first_line(tmp_path, monkeypatch, capsys):
  clock = iter([100.0, 160.0, 170.0])          # start, first line, second line
  monkeypatch.setattr(logger, 'time', type('Clock', (), {'time': lambda: next(clock)}))
  log = logger.Logger(str(tmp_path), total_frames=100_000)
  log.progress(10_000, {'train/return': None}, fps=1000.0)
  first = capsys.readouterr().err
  assert 'none yet (no episode has ended)' in first
  assert 'ETA 1.5 min' in first                # 90k frames at the line's 1000 FPS
  # 5k frames in the 10 s since the first line, an evaluation included: 500 frames/s.
  log.progress(15_000, {'train/return': 12.5, 'eval/return': 30.0}, fps=2000.0)
  second = capsys.readouterr().err
  assert 'train return    12.5' in second and 'eval    30.0' in second
  assert 'ETA 2.8 min' in second and 'elapsed   1.2 min' in second
  log.close()


def test_metric_lines_write_nonfinite_values_as_null(tmp_path):
  log = logger.Logger(str(tmp_path), total_frames=10)
  log.write(5, {'loss/total': float('nan'), 'perf/updates': 3, 'ok': True})
  log.close()
  with open(os.path.join(tmp_path, 'metrics.jsonl')) as f:
    row = json.loads(f.read())
  assert row == {'env_frames': 5, 'loss/total': None, 'perf/updates': 3.0, 'ok': True}
