"""Compile a config's update for an H100 on a machine without a GPU, and count its kernels.

python benchmarks/profiling/gpu_hlo.py --configs baseline fkan_pred --out /tmp/gpu_hlo
python benchmarks/profiling/gpu_hlo.py --configs baseline --set impl.decoder_subpixel=false
XLA_FLAGS=--xla_gpu_enable_triton_gemm=false python benchmarks/profiling/gpu_hlo.py --configs baseline
python benchmarks/profiling/gpu_hlo.py --render 2048      # the env's render of 2048 frames instead
python benchmarks/profiling/gpu_hlo.py --render 2048 --render-backend pallas   # its Pallas kernel
python benchmarks/profiling/gpu_hlo.py --render 2048 --render-backend pallas --ptxas   # + registers, spills
python benchmarks/profiling/gpu_hlo.py --loop --replay-steps 125000   # train.py's training call
python benchmarks/profiling/gpu_hlo.py --configs baseline --seeds 3   # the update of 3 vmapped agents

XLA compiles for a GPU it is described, not one it sees ("deviceless" ahead-of-time
compilation through `jax.experimental.topologies`): the optimised HLO is the program XLA:GPU
would run, its fusions and loops included, so its kernel launches per loop and per scope
(`trace_summary.kernel_launches`) can be counted here and levers compared before any GPU
time is spent. What it cannot give: autotuning (gemm and convolution configurations are
XLA's defaults, not the ones measured on the device) and any time. Checked against the
H100's own HLO of the same update (BENCHMARKS.md): 1,856 / 1,544 / 1,256 launches in the
posterior scan forward / top level / scan backward here, 1,856 / 1,548 / 1,256 there.

Needs JAX's CUDA plugin beside a CPU jaxlib of the same version (`pip install -e '.[gpu]'`);
no GPU, driver or CUDA install. The device description (`H100_SXM`) is the H100 80GB HBM3's:
132 SMs, 50 MiB L2, compute capability 9.0; `--target-config FILE` takes another in the same
text-proto form (xla.GpuTargetConfigProto).

With `--render N` it compiles the env's render of N frames (inside a loop, as benchmarks/env.py
times it) and also lists each kernel of the loop body with the bytes it writes: the render is
bound by its per-pixel intermediates, and this shows how many there are.

With `--loop` it compiles train.py's training call (16 loop iterations, a replay of
`--replay-steps` agent steps) and lists each `copy` of a buffer of 64 MB or more, with the
computation it runs in: a loop-carried buffer that XLA cannot update in place is copied on
every trip, which a small benchmark replay hides.

With `--ptxas` XLA dumps the PTX of every kernel it compiled and the CUDA assembler (ptxas, from
the plugin's nvidia-cuda-nvcc package) reports each kernel's registers per thread and spills:
what bounds a Pallas kernel's occupancy (65,536 registers per SM), known before any GPU time.
"""

import argparse
import json
import os
import re
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
# Before JAX starts: the CUDA plugin's start-up check of the driver fails where there is none,
# and compiling needs no driver.
os.environ.setdefault('JAX_SKIP_CUDA_CONSTRAINTS_CHECK', '1')

H100_SXM = """
gpu_device_info {
  threads_per_block_limit: 1024
  threads_per_warp: 32
  shared_memory_per_block: 49152
  shared_memory_per_core: 233472
  threads_per_core_limit: 2048
  core_count: 132
  fpus_per_core: 128
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000
  l2_cache_size: 52428800
  clock_rate_ghz: 1.98
  device_memory_size: 84929347584
  shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 minor: 0 }
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 8 }
runtime_version { major: 12 minor: 9 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""


def gpu_topology(target_config: str):
  """A one-GPU topology of the described device, made without touching a GPU."""
  from jax.experimental import topologies
  try:
    return topologies.get_topology_desc(platform='cuda', target_config=target_config,
                                        topology='1x1x1')
  except NotImplementedError as e:
    import jax
    raise SystemExit(f'gpu_hlo.py: no CUDA compiler in this JAX ({e}); install the plugin of the '
                     f"same version: pip install 'jax[cuda12]=={jax.__version__}'") from None


def on_gpu(shapes, target_config: str):
  """`shapes` (a tree of shaped values) as abstract arguments placed on the described GPU."""
  import jax
  from jax.experimental import topologies
  from jax.sharding import NamedSharding, PartitionSpec
  mesh = topologies.make_mesh(gpu_topology(target_config), (1,), ('d',))
  sharding = NamedSharding(mesh, PartitionSpec())
  return jax.tree_util.tree_map(
      lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), shapes)


def write_hlo(out_dir, name: str, text: str) -> None:
  """OUT_DIR/NAME.hlo.txt, where an --out folder was given."""
  if out_dir:
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, f'{name}.hlo.txt'), 'w') as f:
      f.write(text)


def compile_update(name: str, overrides, target_config: str, seeds: int = 1) -> tuple:
  """(optimised HLO text, compile seconds) of `agent.update` for config `name`, compiled
  for the described GPU at the config's real sizes (benchmarks/update.py's batch); with
  `seeds` K > 1 vmapped over K agents and their batches, as train.py --seeds runs it."""
  import jax
  from benchmarks.update import fake_batch
  from mjx_kandreamer import agent as agent_lib
  from mjx_kandreamer import config
  cfg = config.load(name, overrides)
  from benchmarks.common import action_size
  agent = agent_lib.Agent(cfg, action_size(cfg))
  one = lambda k: (agent.init_state(k), fake_batch(cfg, k, agent.action_size), k)
  abstract = on_gpu(jax.eval_shape((lambda k: jax.vmap(one)(jax.random.split(k, seeds)))
                                   if seeds > 1 else one, jax.random.PRNGKey(0)), target_config)
  update = jax.vmap(agent.update) if seeds > 1 else agent.update
  t0 = time.perf_counter()
  compiled = jax.jit(update, donate_argnums=0).lower(*abstract).compile()
  return compiled.as_text(), time.perf_counter() - t0


def compile_loop(name: str, overrides, target_config: str, replay_steps: int,
                 iterations: int = 16) -> tuple:
  """(optimised HLO text, compile seconds, temp bytes) of the training call train.py runs
  (loop.make_train_step over `iterations` iterations) with a replay of `replay_steps` agent
  steps, compiled for the described GPU: what the update alone does not show, the replay's
  buffers carried through the loop."""
  import jax
  from mjx_kandreamer import agent as agent_lib
  from mjx_kandreamer import config, loop, preflight
  from mjx_kandreamer.trainer import make_env
  cfg = config.load(name, ['impl.render_backend=pallas', *overrides])
  env = make_env(cfg)
  agent = agent_lib.Agent(cfg, env.action_size)
  capacity = loop.replay_capacity(cfg, replay_steps)
  slots = preflight.eval_slots(cfg, env.agent_steps_per_episode)
  shapes = jax.eval_shape(lambda k: loop.init_state(agent, env, cfg, capacity, k, slots),
                          jax.random.PRNGKey(0))
  abstract = on_gpu(shapes, target_config)
  step = jax.jit(loop.make_train_step(agent, env, cfg, iterations, cfg.impl.fuse_updates),
                 donate_argnums=0)
  t0 = time.perf_counter()
  compiled = step.lower(abstract).compile()
  seconds = time.perf_counter() - t0
  return compiled.as_text(), seconds, compiled.memory_analysis().temp_size_in_bytes


def large_copies(text: str, min_bytes: int) -> list:
  """[(bytes, shape, computation)] of every `copy` instruction writing at least `min_bytes`:
  a buffer XLA could not update in place (a loop-carried store copied on every trip)."""
  out, computation = [], None
  for line in text.splitlines():
    if line and not line[0].isspace() and line.rstrip().endswith('{'):
      computation = line.split()[0 if not line.startswith('ENTRY') else 1].lstrip('%')
    m = re.match(r'\s+(?:ROOT )?%[\w.\-]+ = (\w+\[[\d,]*\])\{[\d,]*\} copy\(', line)
    if m and (written := written_bytes(line)) >= min_bytes:
      out.append((written, m.group(1), computation))
  return out


def compile_render(envs_count: int, target_config: str, backend: str = 'xla') -> tuple:
  """(optimised HLO text, compile seconds) of `envs_count` walker frames rendered in a loop of
  two iterations over distinct poses (benchmarks/env.py's render part, `render_loop`)."""
  import jax
  import envs
  from benchmarks.env import render_loop
  env = envs.make('walker_walk', render_backend=backend)
  states = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), envs_count))
  abstract = on_gpu(states, target_config)
  t0 = time.perf_counter()
  compiled = jax.jit(lambda s: render_loop(env, s, 2)).lower(abstract).compile()
  return compiled.as_text(), time.perf_counter() - t0


_PTXAS_ENTRY = re.compile(r"Compiling entry function '([^']+)'")
_PTXAS_SPILLS = re.compile(r'(\d+) bytes spill stores, (\d+) bytes spill loads')
_PTXAS_REGISTERS = re.compile(r'Used (\d+) registers')


def parse_ptxas(text: str) -> list:
  """[{kernel, registers, spill_stores, spill_loads}] from `ptxas -v`'s report."""
  out = []
  for line in text.splitlines():
    if m := _PTXAS_ENTRY.search(line):
      out.append(dict(kernel=m.group(1), registers=None, spill_stores=0, spill_loads=0))
    elif out and (m := _PTXAS_SPILLS.search(line)):
      out[-1].update(spill_stores=int(m.group(1)), spill_loads=int(m.group(2)))
    elif out and (m := _PTXAS_REGISTERS.search(line)):
      out[-1]['registers'] = int(m.group(1))
  return out


def ptxas_path() -> str:
  import importlib.util
  import shutil
  spec = importlib.util.find_spec('nvidia.cuda_nvcc')
  if spec is not None and spec.submodule_search_locations:
    path = os.path.join(list(spec.submodule_search_locations)[0], 'bin', 'ptxas')
    if os.path.isfile(path):
      return path
  path = shutil.which('ptxas')
  if path is None:
    raise SystemExit("gpu_hlo.py --ptxas: no ptxas (pip install nvidia-cuda-nvcc-cu12, which "
                     "jax[cuda12] brings, or put CUDA's bin on PATH)")
  return path


def ptxas_reports(dump_dir: str) -> list:
  """Registers and spills of every kernel in the PTX files XLA dumped into `dump_dir`."""
  import subprocess
  ptxas, out = ptxas_path(), []
  for name in sorted(os.listdir(dump_dir)):
    if not name.endswith('.ptx'):
      continue
    path = os.path.join(dump_dir, name)
    with open(path) as f:
      target = re.search(r'^\.target\s+(\w+)', f.read(), re.M)
    arch = target.group(1) if target else 'sm_90'
    run = subprocess.run([ptxas, f'-arch={arch}', '-v', path, '-o', os.devnull],
                         capture_output=True, text=True)
    out += parse_ptxas(run.stderr)
  return out


_BYTES = {'pred': 1, 's8': 1, 'u8': 1, 'bf16': 2, 'f16': 2, 's32': 4, 'u32': 4, 'f32': 4}


def written_bytes(line: str) -> int:
  """Bytes of the result shape(s) of one HLO instruction line."""
  rhs = line.split('=', 1)[1].strip()
  result = rhs[1:rhs.index(')')] if rhs.startswith('(') else rhs.split(' ', 1)[0]
  total = 0
  for dtype, dims in re.findall(r'\b(pred|s8|u8|bf16|f16|s32|u32|f32)\[([\d,]*)\]', result):
    total += _BYTES[dtype] * int(np.prod([int(d) for d in dims.split(',') if d]))
  return total


def _launches(text: str):
  """(instruction, region, bytes written) of every kernel-launching instruction, in order."""
  from benchmarks.profiling.trace_summary import FUSED_CALLEE, LAUNCH, instruction_lines, hlo_regions
  regions, fused = hlo_regions(text), set(FUSED_CALLEE.findall(text))
  for comp, line in instruction_lines(text):
    m = LAUNCH.match(line)
    if m and comp not in fused:
      yield m.group(1), regions.get(m.group(1), 'top'), written_bytes(line)


def program_kernels(text: str) -> list:
  """[(instruction, bytes written)] of every kernel the program launches (each once)."""
  return [(name, written) for name, _, written in _launches(text)]


def written_per_region(text: str) -> dict:
  """{region: bytes its kernels write per program call} (loops times their trip counts):
  a floor under the program's HBM traffic, which reads at least as much again."""
  out = {}
  for _, region, written in _launches(text):
    runs = int(np.prod([int(t) for t in re.findall(r'\(x(\d+)\)', region)]))
    out[region] = out.get(region, 0) + runs * written
  return out


def loop_kernels(text: str) -> list:
  """[(instruction, bytes written)] of the kernels launched inside while loops."""
  return [(name, written) for name, region, written in _launches(text) if region != 'top']


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--configs', nargs='+', default=['baseline'])
  p.add_argument('--set', dest='overrides', action='append', default=[])
  p.add_argument('--out', default=None, metavar='DIR', help='write DIR/CONFIG.hlo.txt')
  p.add_argument('--seeds', type=int, default=1, metavar='K',
                 help='the update vmapped over K agents (train.py --seeds K)')
  p.add_argument('--target-config', default=None, metavar='FILE',
                 help='GpuTargetConfigProto text of the device (default: an H100 80GB HBM3)')
  p.add_argument('--render', type=int, default=None, metavar='N',
                 help="compile the env's render of N frames instead of the configs' updates")
  p.add_argument('--render-backend', default='xla', choices=['auto', 'xla', 'pallas'],
                 help="with --render: envs.make's render_backend")
  p.add_argument('--loop', action='store_true',
                 help="compile train.py's training call (16 iterations) instead of the update, and "
                      'list the copies of buffers of at least 64 MB')
  p.add_argument('--replay-steps', type=int, default=125_000,
                 help="with --loop: agent steps the replay holds (125000: a 250k-frame run's)")
  p.add_argument('--ptxas', action='store_true',
                 help="report every compiled kernel's registers per thread and spills (ptxas -v)")
  p.add_argument('--top', type=int, default=12, help='scopes (kernels, with --ptxas) to list')
  p.add_argument('--scope-depth', type=int, default=2)
  args = p.parse_args(argv)
  if args.seeds < 1:
    p.error(f'--seeds {args.seeds}: must be >= 1')
  if args.seeds > 1 and (args.loop or args.render is not None):
    p.error('--seeds: compiles the update alone, not with --loop or --render')
  target = H100_SXM
  if args.target_config:
    try:
      with open(args.target_config) as f:
        target = f.read()
    except OSError as e:
      p.error(f'--target-config: {e}')
  dump_dir = None
  if args.ptxas:
    import tempfile
    ptxas_path()                                   # fail before compiling, not after
    dump_dir = tempfile.mkdtemp(prefix='gpu_hlo_ptx_')
    os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') + f' --xla_dump_to={dump_dir}').strip()
  from benchmarks.profiling.trace_summary import kernel_launches, kernel_table

  def report_ptxas():
    if dump_dir is None:
      return
    kernels = sorted(ptxas_reports(dump_dir), key=lambda k: -(k['registers'] or 0))
    print(f'# ptxas: {len(kernels)} kernels; most registers per thread first (PTX in {dump_dir})')
    for k in kernels[:args.top]:
      print(f"{k['registers']:>5} registers  {k['spill_stores']:>5} B spilled  {k['kernel']}")
  if args.render is not None:
    if args.render < 1:
      p.error(f'--render {args.render}: must be >= 1')
    text, seconds = compile_render(args.render, target, args.render_backend)
    write_hlo(args.out, f'render_{args.render_backend}_{args.render}', text)
    kernels = loop_kernels(text)
    print(json.dumps(dict(program='render', backend=args.render_backend, envs=args.render, compile_s=round(seconds, 1),
                          kernels_per_frame_batch=len(kernels),
                          mb_written_per_frame_batch=round(sum(b for _, b in kernels) / 1e6, 1))))
    for name, written in kernels:
      print(f'{written / 1e6:>9.1f} MB  {name}')
    report_ptxas()
    return
  if args.loop:
    for name in args.configs:
      text, seconds, temp = compile_loop(name, args.overrides, target, args.replay_steps)
      write_hlo(args.out, f'{name}_loop', text)
      copies = large_copies(text, 64 << 20)
      print(json.dumps(dict(program='loop', config=name, overrides=args.overrides,
                            replay_steps=args.replay_steps, compile_s=round(seconds, 1),
                            temp_mb=round(temp / 1e6, 1), large_copies=len(copies),
                            mb_copied=round(sum(b for b, _, _ in copies) / 1e6, 1))))
      for written, shape, computation in copies:
        print(f'{written / 1e6:>9.1f} MB  {shape}  in {computation}')
    return
  for name in args.configs:
    text, seconds = compile_update(name, args.overrides, target, args.seeds)
    write_hlo(args.out, name, text)
    regions, scopes = kernel_table(kernel_launches(text, args.scope_depth), args.top)
    print(json.dumps(dict(config=name, overrides=args.overrides, seeds=args.seeds,
                          xla_flags=os.environ.get('XLA_FLAGS', ''), compile_s=round(seconds, 1),
                          launches=sum(n for _, n in regions), regions=dict(regions),
                          mb_written={k: round(v / 1e6, 1)
                                      for k, v in written_per_region(text).items()})))
    for (region, scope), n in scopes:
      print(f'{n:>9,}  {region}: {scope}')
  report_ptxas()


if __name__ == '__main__':
  main()
