"""Summarise a JAX profiler trace (the perfetto JSON that `update.py --trace` writes).

python benchmarks/trace_summary.py TRACE_DIR_OR_FILE [--updates 3] [--top 25]

Reads every *perfetto_trace.json.gz under the path. Device events are the complete ('X')
events of processes named like /device:GPU. Prints per update: the kernel count, the busy time
(kernel time summed over streams), the span from the first kernel's start to the last one's end,
their ratio, and a histogram of kernel durations. Then the top kernels by total time. Many
short kernels with a low busy/span ratio mean launch-bound; a few long ones mean compute- or
memory-bound.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import sys

BUCKETS_US = (2, 5, 10, 20, 50, 100, 1000)


def load_events(path: str, device_pattern: str = '/device:'):
  files = [path] if os.path.isfile(path) else sorted(
      glob.glob(os.path.join(path, '**', '*perfetto_trace.json.gz'), recursive=True))
  if not files:
    raise FileNotFoundError(f'{path}: no *perfetto_trace.json.gz in it or below it')
  events = []
  for f in files:
    opener = gzip.open if f.endswith('.gz') else open
    with opener(f, 'rt') as fh:
      data = json.load(fh)
    trace = data['traceEvents'] if isinstance(data, dict) else data
    names = {e['pid']: e.get('args', {}).get('name', '') for e in trace
             if e.get('ph') == 'M' and e.get('name') == 'process_name'}
    events += [e for e in trace if e.get('ph') == 'X' and device_pattern in names.get(e.get('pid'), '')]
  return events


def summarise(events, updates: int = 1, top: int = 25) -> dict:
  if not events:
    raise ValueError('no device events in the trace (was it taken on a GPU?)')
  durs = [float(e.get('dur', 0.0)) for e in events]
  start = min(float(e['ts']) for e in events)
  end = max(float(e['ts']) + float(e.get('dur', 0.0)) for e in events)
  by_name = collections.defaultdict(lambda: [0, 0.0])
  for e, d in zip(events, durs):
    by_name[e['name']][0] += 1
    by_name[e['name']][1] += d
  hist = collections.Counter()
  for d in durs:
    hist[next((f'<{b}us' for b in BUCKETS_US if d < b), f'>={BUCKETS_US[-1]}us')] += 1
  return {
      'kernels_per_update': len(events) / updates,
      'busy_ms_per_update': sum(durs) / updates / 1e3,
      'span_ms_per_update': (end - start) / updates / 1e3,
      'busy_over_span': sum(durs) / max(end - start, 1e-9),
      'mean_kernel_us': sum(durs) / len(durs),
      'histogram': {k: hist[k] / updates for k in [f'<{b}us' for b in BUCKETS_US] +
                    [f'>={BUCKETS_US[-1]}us'] if hist[k]},
      'top': sorted(((n, c / updates, t / updates / 1e3) for n, (c, t) in by_name.items()),
                    key=lambda x: -x[2])[:top],
  }


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('path')
  p.add_argument('--updates', type=int, default=3, help='updates in the trace (update.py: 3)')
  p.add_argument('--top', type=int, default=25)
  p.add_argument('--device', default='/device:', help='process-name pattern of device events')
  args = p.parse_args(argv)
  try:
    s = summarise(load_events(args.path, args.device), args.updates, args.top)
  except (FileNotFoundError, ValueError) as e:
    print(f'trace_summary.py: {e}', file=sys.stderr)
    return 2
  print(f'kernels per update {s["kernels_per_update"]:,.0f}; busy {s["busy_ms_per_update"]:.2f} ms; '
        f'span {s["span_ms_per_update"]:.2f} ms; busy/span {s["busy_over_span"]:.2f}; '
        f'mean kernel {s["mean_kernel_us"]:.1f} us')
  print('durations per update: ' + ', '.join(f'{k} {v:,.0f}' for k, v in s['histogram'].items()))
  print(f'\n{"count":>8} {"ms":>8}  kernel (per update)')
  for name, count, ms in s['top']:
    print(f'{count:>8.0f} {ms:>8.3f}  {name[:100]}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
