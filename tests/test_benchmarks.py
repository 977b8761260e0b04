"""The benchmark helpers that run offline: the trace summary on a hand-made trace."""

import gzip
import json

import pytest

from benchmarks import trace_summary


def _trace(tmp_path):
  events = [
      {'ph': 'M', 'name': 'process_name', 'pid': 1, 'args': {'name': '/device:GPU:0 (pid 1)'}},
      {'ph': 'M', 'name': 'process_name', 'pid': 2, 'args': {'name': '/host:CPU'}},
      {'ph': 'X', 'pid': 1, 'tid': 7, 'name': 'fusion.1', 'ts': 100.0, 'dur': 4.0},
      {'ph': 'X', 'pid': 1, 'tid': 7, 'name': 'fusion.1', 'ts': 110.0, 'dur': 4.0},
      {'ph': 'X', 'pid': 1, 'tid': 7, 'name': 'gemm', 'ts': 120.0, 'dur': 180.0},
      {'ph': 'X', 'pid': 2, 'tid': 1, 'name': 'host op', 'ts': 0.0, 'dur': 5000.0},
  ]
  path = tmp_path / 'x.perfetto_trace.json.gz'
  with gzip.open(path, 'wt') as f:
    json.dump({'traceEvents': events}, f)
  return path


def test_trace_summary_by_hand(tmp_path):
  _trace(tmp_path)
  s = trace_summary.summarise(trace_summary.load_events(str(tmp_path)), updates=2)
  assert s['kernels_per_update'] == 1.5                   # 3 device kernels over 2 updates
  assert s['busy_ms_per_update'] == pytest.approx(0.094)  # (4 + 4 + 180) us / 2
  assert s['span_ms_per_update'] == pytest.approx(0.100)  # 100 .. 300 us / 2
  assert s['histogram'] == {'<5us': 1.0, '<1000us': 0.5}
  assert s['top'][0][0] == 'gemm'


def test_trace_summary_errors(tmp_path, capsys):
  assert trace_summary.main([str(tmp_path)]) == 2
  assert 'no *perfetto_trace.json.gz' in capsys.readouterr().err
