"""Summarise a JAX profiler trace (the perfetto JSON that `update.py --trace` writes).

python benchmarks/profiling/trace_summary.py TRACE_DIR_OR_FILE [--updates 3] [--top 25] [--hlo FILE]
python benchmarks/profiling/trace_summary.py - --hlo FILE --kernels      # the HLO alone, no trace

Reads every *perfetto_trace.json.gz under the path. Device events are the complete ('X')
events of processes named like /device:GPU. Prints per update: the kernel count, the busy time
(kernel time summed over streams), the span from the first kernel's start to the last one's end,
their ratio, and a histogram of kernel durations. Then the top kernels by total time. Many
short kernels with a low busy/span ratio mean launch-bound; a few long ones mean compute- or
memory-bound.

With `--hlo` (the optimised HLO that `update.py --hlo` writes) each kernel is attributed to the
loop of the program it runs in: the top level, or a while loop (nested loops named
outer/inner) with its trip count. That splits one update's kernels and time between the
posterior scan forward and backward, the imagination scan and the rest, in one trace; and
to the scope of the JAX program that made it (its op_name, 'grad ' for a backward pass): the
time per part (encoder, decoder, posterior step, imagination, critic, optimizer, env).

With `--kernels` (and `--hlo`, no trace) it counts from the HLO alone which instructions
launch kernels, per loop (times its trip counts) and per scope of the JAX program that made
them (their op_name, e.g. RSSM.post_step/RSSM.post_logits): what each part of an update costs
in launches, on any machine the HLO was copied to.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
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


_COMPUTATION = re.compile(r'^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$')
_INSTRUCTION = re.compile(r'^\s+(?:ROOT\s+)?%?([\w.\-]+)\s*=')
_CALLEES = re.compile(r'(?:body|to_apply|calls|condition|true_computation|false_computation)'
                      r'=%?([\w.\-]+)|branch_computations=\{([^}]*)\}')
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"')


def instruction_lines(text: str):
  """(computation name, line) for every instruction line of optimised HLO text."""
  current = None
  for line in text.splitlines():
    m = _COMPUTATION.match(line)
    if m and '=' not in line.split('{')[0].split('(')[0]:
      current = m.group(1)
    elif current and _INSTRUCTION.match(line):
      yield current, line


def hlo_regions(text: str) -> dict:
  """{instruction name: region} from optimised HLO text, where the region is 'top' or the
  chain of while loops around the instruction, e.g. 'while.3 (x4)/while.9 (x8)'."""
  comp_of, calls, loops = {}, collections.defaultdict(list), {}
  for current, line in instruction_lines(text):
    name = _INSTRUCTION.match(line).group(1)
    comp_of[name] = current
    is_while = re.search(r'=\s*[^=]*\bwhile\(', line) is not None
    if is_while:
      trip = _TRIP.search(line)
      loops[name] = f'{name} (x{trip.group(1)})' if trip else name
    for single, several in _CALLEES.findall(line):
      for callee in ([single] if single else re.findall(r'%?([\w.\-]+)', several)):
        calls[callee].append((name if is_while else None, current))
  region_of_comp = {}

  def region(comp, depth=0):
    if comp in region_of_comp:
      return region_of_comp[comp]
    out = 'top'
    if comp in calls and depth < 50:
      loop, parent = calls[comp][0]
      outer = region(parent, depth + 1)
      if loop is None:
        out = outer
      else:
        out = loops[loop] if outer == 'top' else f'{outer}/{loops[loop]}'
    region_of_comp[comp] = out
    return out
  return {name: region(comp) for name, comp in comp_of.items()}


LAUNCH = re.compile(r'^\s+(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*.*?\s(fusion|custom-call|copy)\(')
FUSED_CALLEE = re.compile(r'\s(?:fusion|reduce|reduce-window|scatter|sort|map|select-and-scatter|all-reduce)\(.*?(?:calls|to_apply)=%?([\w.\-]+)')
_OP_NAME = re.compile(r'op_name="([^"]+)"')
_WRAPPERS = ('jit(', 'jvp(', 'transpose(', 'eval_jaxpr', 'checkpoint', 'vmap(', 'pjit', 'while', 'body',
             'remat', 'custom_jvp', 'custom_vjp', 'closed_call')


def kernel_launches(text: str, scope_depth: int = 2) -> list:
  """[(region, runs per program call, scope)] for each HLO instruction that launches a kernel
  (a fusion, custom call or copy outside any fused computation), read from optimised HLO text
  alone, no trace needed. `runs` multiplies the trip counts of the loops around it; `scope` is
  the first `scope_depth` parts of its op_name with JAX's wrappers (jvp, transpose, ...) left
  out, e.g. 'RSSM.post_step/RSSM.post_logits'."""
  regions = hlo_regions(text)
  fused = set(FUSED_CALLEE.findall(text))
  out = []
  for current, line in instruction_lines(text):
    m = LAUNCH.match(line)
    if not m or current in fused:
      continue
    region = regions.get(m.group(1), 'top')
    runs = 1
    for trip in re.findall(r'\(x(\d+)\)', region):
      runs *= int(trip)
    out.append((region, runs, _scope(line, scope_depth)))
  return out


def _scope(line: str, depth: int, mark_grads: bool = False) -> str:
  """The first `depth` parts of an HLO line's op_name with JAX's wrappers left out; with
  `mark_grads`, prefixed 'grad ' where the op_name runs through a transpose (a backward pass)."""
  name = _OP_NAME.search(line)
  full = name.group(1) if name else '?'
  parts = [p for p in full.split('/') if p and not p.startswith(_WRAPPERS)]
  scope = '/'.join(parts[:depth]) or '?'
  return f'grad {scope}' if mark_grads and 'transpose(' in full else scope


def hlo_scopes(text: str, depth: int = 2) -> dict:
  """{instruction name: scope} for every kernel-launching HLO instruction (see `_scope`), so
  that `by_region` can sum a trace's kernel time per part of the program (encoder, decoder,
  posterior step, imagination, optimizer) and per direction (forward, 'grad')."""
  fused = set(FUSED_CALLEE.findall(text))
  return {m.group(1): _scope(line, depth, mark_grads=True)
          for current, line in instruction_lines(text)
          if (m := LAUNCH.match(line)) and current not in fused}


def kernel_table(launches, top: int = 25) -> tuple:
  """Launches per program call by region, and the `top` scopes by launches per call."""
  by_region, by_scope = collections.Counter(), collections.Counter()
  for region, runs, scope in launches:
    by_region[region] += runs
    by_scope[(region, scope)] += runs
  return by_region.most_common(), by_scope.most_common(top)


def _kernel_ops(event) -> list:
  """Names of the HLO instruction a device event may have run for, best first: the
  profiler's hlo_op argument, then the kernel's own name (XLA names a fusion's kernel after
  the fusion, '.' as '_'). Inside a CUDA graph hlo_op names the command buffer
  ('command_buffer_1') and only the kernel name names the fusion."""
  args = event.get('args') or {}
  return [n for n in (args.get('hlo_op'), event.get('name'), args.get('long_name', '').split(' ')[0]) if n]


def by_region(events, regions: dict, updates: int = 1, missed: list | None = None,
              module: str | None = None) -> list:
  """[(region, kernels per update, busy ms per update)], largest time first. Events of
  another program than `module` (the profiler's hlo_module, e.g. 'jit_update'; None: any)
  count as 'other programs'; events whose instruction is not in `regions` as
  'unattributed', and their (op, event) pairs are appended to `missed` when it is given."""
  alias = {k.replace('.', '_'): v for k, v in regions.items()}
  acc = collections.defaultdict(lambda: [0, 0.0])
  for e in events:
    ops = _kernel_ops(e)
    hlo_module = (e.get('args') or {}).get('hlo_module')
    r = None
    if module and hlo_module and hlo_module != module:
      r = 'other programs'
    for op in ops:
      if r is not None:
        break
      r = regions.get(op) or alias.get(op.replace('.', '_'))
    if r is None:
      r = 'unattributed'
      if missed is not None:
        missed.append((ops[0] if ops else '', e))
    acc[r][0] += 1
    acc[r][1] += float(e.get('dur', 0.0))
  return sorted(((r, c / updates, t / updates / 1e3) for r, (c, t) in acc.items()),
                key=lambda x: -x[2])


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
  p.add_argument('--hlo', default=None, help='optimised HLO text: kernels and time per loop')
  p.add_argument('--kernels', action='store_true',
                 help='with --hlo and no trace: kernel launches per loop and per scope, from the HLO alone')
  p.add_argument('--scope-depth', type=int, default=2, help='op_name parts that name a scope')
  p.add_argument('--module', default='jit_update',
                 help="the traced program's hlo_module; kernels of others are counted apart")
  args = p.parse_args(argv)
  if args.kernels:
    if not args.hlo:
      p.error('--kernels reads the HLO: give --hlo FILE')
    try:
      with open(args.hlo) as f:
        per_region, per_scope = kernel_table(kernel_launches(f.read(), args.scope_depth), args.top)
    except FileNotFoundError as e:
      print(f'trace_summary.py: {e}', file=sys.stderr)
      return 2
    print(f'{"launches":>9}  region (per program call)')
    for region, n in per_region:
      print(f'{n:>9,}  {region}')
    print(f'\n{"launches":>9}  region: scope')
    for (region, scope), n in per_scope:
      print(f'{n:>9,}  {region}: {scope}')
    return 0
  try:
    events = load_events(args.path, args.device)
    s = summarise(events, args.updates, args.top)
    if args.hlo:
      with open(args.hlo) as f:
        text = f.read()
      names = hlo_regions(text)
      missed = []
      regions = by_region(events, names, args.updates, missed, args.module)
      scopes = by_region(events, hlo_scopes(text, args.scope_depth), args.updates, None,
                         args.module)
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
  if args.hlo:
    print(f'\n{"kernels":>8} {"busy ms":>8}  region (per update)')
    for name, count, ms in regions:
      print(f'{count:>8.0f} {ms:>8.3f}  {name}')
    print(f'\n{"kernels":>8} {"busy ms":>8}  scope (per update; grad: backward pass)')
    for name, count, ms in scopes[:args.top]:
      print(f'{count:>8.0f} {ms:>8.3f}  {name}')
    if missed:   # what to match them by: the events' names and arguments beside HLO names
      print(f'\nunattributed, first of {len(missed)}:')
      for op, e in missed[:5]:
        print(f'  op {op!r}; name {e.get("name", "")[:80]!r}; args {str(e.get("args"))[:300]}')
      print('  HLO names, a sample: ' + ', '.join(list(names)[:: max(1, len(names) // 12)][:12]))
  return 0


if __name__ == '__main__':
  sys.exit(main())
