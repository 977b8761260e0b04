"""The benchmark helpers that run offline (the trace summary on a hand-made trace, the HLO
counts) and the goal benchmarks at the smoke sizes on the CPU."""

import gzip
import json
import os

import numpy as np
import pytest

from benchmarks.profiling import trace_summary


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


HLO = '''HloModule jit_update

%fused_add (p0: f32[4]) -> f32[4] {
  %p0 = f32[4]{0} parameter(0)
  ROOT %add.1 = f32[4]{0} add(%p0, %p0)
}

%inner_body (arg: (s32[], f32[4])) -> (s32[], f32[4]) {
  %arg = (s32[], f32[4]) parameter(0)
  %gemm.7 = f32[4]{0} custom-call(%arg), custom_call_target="__cublas$gemm"
  ROOT %tuple.2 = (s32[], f32[4]) tuple(%gemm.7)
}

%outer_body (arg: (s32[], f32[4])) -> (s32[], f32[4]) {
  %arg = (s32[], f32[4]) parameter(0)
  %loop_add_fusion.3 = f32[4]{0} fusion(%arg), kind=kLoop, calls=%fused_add
  ROOT %while.9 = (s32[], f32[4]) while(%arg), condition=%cond, body=%inner_body, backend_config={"known_trip_count":{"n":"8"}}
}

ENTRY %main.1 (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %fusion.5 = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_add
  ROOT %while.2 = (s32[], f32[4]) while(%x), condition=%cond, body=%outer_body, backend_config={"known_trip_count":{"n":"4"}}
}
'''


def test_trace_regions_from_hlo():
  regions = trace_summary.hlo_regions(HLO)
  assert regions['fusion.5'] == 'top'
  assert regions['loop_add_fusion.3'] == 'while.2 (x4)'
  assert regions['gemm.7'] == 'while.2 (x4)/while.9 (x8)'
  events = [{'name': 'loop_add_fusion_3', 'dur': 2.0},                       # by kernel name
            {'name': 'sm90_gemm', 'dur': 10.0, 'args': {'hlo_op': 'gemm.7'}},  # by hlo_op
            {'name': 'sm90_gemm', 'dur': 10.0, 'args': {'hlo_op': 'gemm.7'}},
            {'name': 'memcpy', 'dur': 1.0},
            # inside a CUDA graph hlo_op names the command buffer, the kernel name the fusion
            {'name': 'fusion_5', 'dur': 4.0, 'args': {'hlo_op': 'command_buffer_1',
                                                      'hlo_module': 'jit_update'}},
            {'name': 'loop_slice_fusion', 'dur': 6.0, 'args': {'hlo_module': 'jit_squeeze'}}]
  rows = trace_summary.by_region(events, regions, updates=2, module='jit_update')
  assert rows[0] == ('while.2 (x4)/while.9 (x8)', 1.0, pytest.approx(0.010))
  assert ('while.2 (x4)', 0.5, pytest.approx(0.001)) in rows
  assert ('top', 0.5, pytest.approx(0.002)) in rows
  assert ('other programs', 0.5, pytest.approx(0.003)) in rows
  assert ('unattributed', 0.5, pytest.approx(0.0005)) in rows


def test_kernel_launches_from_hlo_alone():
  launches = trace_summary.kernel_launches(HLO)
  assert sorted((r, n) for r, n, _ in launches) == [
      ('top', 1), ('while.2 (x4)', 4), ('while.2 (x4)/while.9 (x8)', 32)]
  by_region, by_scope = trace_summary.kernel_table(launches)
  assert by_region[0] == ('while.2 (x4)/while.9 (x8)', 32)
  assert sum(n for _, n in by_region) == 37


def test_kernel_table_cli(tmp_path, capsys):
  path = tmp_path / 'u.hlo.txt'
  path.write_text(HLO)
  assert trace_summary.main(['-', '--hlo', str(path), '--kernels']) == 0
  assert 'while.2 (x4)/while.9 (x8)' in capsys.readouterr().out
  with pytest.raises(SystemExit):                     # --kernels needs the HLO
    trace_summary.main(['-', '--kernels'])
  assert trace_summary.main(['-', '--hlo', str(tmp_path / 'missing'), '--kernels']) == 2


def test_kernel_launches_scope_drops_jax_wrappers():
  hlo = HLO.replace('calls=%fused_add\n  ROOT %while.9',
                    'calls=%fused_add, metadata={op_name="jit(update)/jvp(jvp())/while/body/'
                    'closed_call/RSSM.post_step/RSSM.core/add"}\n  ROOT %while.9')
  scopes = {s for _, _, s in trace_summary.kernel_launches(hlo, scope_depth=2)}
  assert 'RSSM.post_step/RSSM.core' in scopes


def test_gpu_hlo_without_cuda_plugin_says_what_to_install(monkeypatch):
  """Where JAX has no CUDA compiler (CI), gpu_hlo.py stops with the pip line to fix it; a bad
  --target-config path or --seeds is refused by name before anything is built."""
  import importlib.util
  from benchmarks.profiling import gpu_hlo
  for bad in (['--target-config', '/nonexistent/target.txtpb'], ['--seeds', '0'],
              ['--seeds', '2', '--loop']):
    with pytest.raises(SystemExit) as e:
      gpu_hlo.main(['--configs', 'smoke'] + bad)
    assert e.value.code == 2
  if importlib.util.find_spec('jax_plugins') is not None:
    pytest.skip('the CUDA plugin is installed here: gpu_hlo.py would compile')
  with pytest.raises(SystemExit, match=r"pip install 'jax\[cuda12\]=="):
    gpu_hlo.main(['--configs', 'smoke'])


def test_render_ab_saves_frames_and_compares_them_with_mujoco(tmp_path, capsys):
  """render_ab.py --save writes frames and poses; --against-mujoco reads them back and scores
  them against MuJoCo's renderer and this machine's ray caster (the same render.py on both
  sides here, so no pixel differs)."""
  mujoco = pytest.importorskip('mujoco')
  from benchmarks import render_ab
  from envs import render
  from envs.walker import XML_PATH
  model = mujoco.MjModel.from_xml_path(XML_PATH)
  try:
    mujoco.Renderer(model, 8, 8).close()
  except Exception as e:  # pragma: no cover - a machine without EGL
    pytest.skip(f'MuJoCo renderer unavailable: {e}')
  saved = tmp_path / 'ab.npz'
  render_ab.main(['--old', render.__file__, '--envs', '64', '--repeats', '1', '--save', str(saved)])
  assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])['max_diff'] == 0
  render_ab.main(['--against-mujoco', str(saved)])
  result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  for name in ('saved old', 'saved new', 'here'):
    assert result[name]['frac_pixels_over_8_vs_here'] == 0.0
    assert 0 < result[name]['mae_mean'] <= 8 and result[name]['mae_max'] <= 12
  with pytest.raises(SystemExit):
    render_ab.main(['--against-mujoco', str(tmp_path / 'missing.npz')])
  with pytest.raises(SystemExit):                 # neither --old nor --against-mujoco
    render_ab.main([])
  with pytest.raises(SystemExit):                 # kernel options without the kernel
    render_ab.main(['--old', render.__file__, '--tile', '128'])


def test_gpu_hlo_written_bytes_of_one_and_several_results():
  from benchmarks.profiling import gpu_hlo
  one = '  %loop_divide_fusion = f32[2048,4096,3]{2,1,0} fusion(%p.1, %p.2), kind=kLoop, calls=%f'
  several = ('  %fusion.7 = (pred[2048,4096]{1,0}, f32[2048,4096]{1,0}, s32[2,3]{1,0}) '
             'fusion(%a), kind=kLoop, calls=%g')
  assert gpu_hlo.written_bytes(one) == 4 * 2048 * 4096 * 3
  assert gpu_hlo.written_bytes(several) == 2048 * 4096 * (1 + 4) + 4 * 6
  assert gpu_hlo.written_bytes('  ROOT %c = pred[] fusion(%x), kind=kLoop, calls=%h') == 1


def test_gpu_hlo_lists_large_copies_with_their_computation():
  from benchmarks.profiling import gpu_hlo
  text = '\n'.join([
      '%region_8.1 (arg: (bf16[16,7813,2048])) -> bf16[16,7813,2048] {',
      '  %copy.5 = bf16[16,7813,2048]{2,1,0} copy(%arg), metadata={scheduling_name="copy.5"}',
      '  %copy.6 = f32[4,16]{1,0} copy(%x)',
      '}',
      'ENTRY %main.3 (p: u8[16,7813,64,64,3]) -> u8[16,7813,64,64,3] {',
      '  ROOT %copy.7 = u8[16,7813,64,64,3]{4,3,2,1,0} copy(%p)',
      '  %fusion.2 = bf16[16,7813,2048]{2,1,0} fusion(%q), kind=kLoop, calls=%f',
      '}'])
  assert gpu_hlo.large_copies(text, 64 << 20) == [
      (16 * 7813 * 2048 * 2, 'bf16[16,7813,2048]', 'region_8.1'),
      (16 * 7813 * 64 * 64 * 3, 'u8[16,7813,64,64,3]', 'main.3')]


def test_gpu_hlo_parses_ptxas_reports():
  from benchmarks.profiling import gpu_hlo
  text = """ptxas info    : 0 bytes gmem
ptxas info    : Compiling entry function 'walker_render' for 'sm_90a'
ptxas info    : Function properties for walker_render
    72 bytes stack frame, 72 bytes spill stores, 64 bytes spill loads
ptxas info    : Used 255 registers, used 0 barriers, 72 bytes cumulative stack size
ptxas info    : Compiling entry function 'loop_add_fusion' for 'sm_90'
ptxas info    : Function properties for loop_add_fusion
    0 bytes stack frame, 0 bytes spill stores, 0 bytes spill loads
ptxas info    : Used 18 registers, used 0 barriers
"""
  assert gpu_hlo.parse_ptxas(text) == [
      dict(kernel='walker_render', registers=255, spill_stores=72, spill_loads=64),
      dict(kernel='loop_add_fusion', registers=18, spill_stores=0, spill_loads=0)]


def test_gpu_hlo_bytes_written_per_region_count_trip_counts():
  from benchmarks.profiling import gpu_hlo
  # Each kernel writes f32[4] (16 bytes): once at the top, 4 times in while.2, 32 in while.9.
  assert gpu_hlo.written_per_region(HLO) == {
      'top': 16, 'while.2 (x4)': 4 * 16, 'while.2 (x4)/while.9 (x8)': 32 * 16}
  assert len(gpu_hlo.program_kernels(HLO)) == 3


def test_trace_time_per_scope_marks_backward_passes():
  hlo = HLO.replace('calls=%fused_add\n  ROOT %while.9',
                    'calls=%fused_add, metadata={op_name="jit(update)/transpose(jvp(Agent.loss))/'
                    'Decoder/conv"}\n  ROOT %while.9')
  hlo = hlo.replace('calls=%fused_add\n  ROOT %while.2',
                    'calls=%fused_add, metadata={op_name="jit(update)/jvp(Agent.loss)/Decoder/'
                    'conv"}\n  ROOT %while.2')
  scopes = trace_summary.hlo_scopes(hlo)
  assert scopes['loop_add_fusion.3'] == 'grad Decoder/conv'
  assert scopes['fusion.5'] == 'Decoder/conv'
  events = [{'name': 'loop_add_fusion_3', 'dur': 3.0}, {'name': 'fusion_5', 'dur': 1.0}]
  rows = trace_summary.by_region(events, scopes)
  assert rows == [('grad Decoder/conv', 1, pytest.approx(0.003)),
                  ('Decoder/conv', 1, pytest.approx(0.001))]


def test_trace_summary_cli_with_hlo(tmp_path, capsys):
  _trace(tmp_path)
  hlo = tmp_path / 'u.hlo.txt'
  hlo.write_text(HLO)
  assert trace_summary.main([str(tmp_path), '--hlo', str(hlo), '--updates', '2']) == 0
  out = capsys.readouterr().out
  assert 'region (per update)' in out and 'scope (per update' in out


def test_the_loop_and_update_benchmarks_run_and_report_their_figures():
  """loop.py (two vmapped seeds, with impl.eval_in_loop's slots) and update.py at the smoke
  sizes on the CPU: what a GPU call runs, so that a broken one fails here and not on the
  device."""
  from benchmarks import loop, update
  row = loop.run_one('smoke', ['impl.eval_in_loop=true'], iterations=2, calls=1, seeds=2,
                     with_eval=True)
  assert row['seeds'] == 2 and row['updates_per_call'] > 0 and row['fps_policy'] > 0
  assert 0 < row['env_share'] < 1
  assert row['fps_policy_per_seed'] * 2 == pytest.approx(row['fps_policy'], abs=0.2)  # 0.1-rounded
  # The timed calls carry both seeds' evaluations in flight, so none costs time outside them.
  assert row['eval_in_loop'] and row['eval_s'] == 0.0
  assert row['fps_policy_with_eval'] == pytest.approx(row['fps_policy'], rel=1e-3)
  row = update.run_one('smoke', [], repeats=2, queue=2, scan=False)
  assert row['finite'] and row['queued_ms'] > 0 and row['single_ms'] > 0


def test_the_layer_benchmark_times_each_configs_head_as_the_agent_builds_it():
  # The heads' parameter counts are the configs' derivations (configs/kan_pred.toml: the KAN
  # reward head 670,955; configs/fkan_ac.toml: the actor 806,898 + 420) and the baseline's
  # 721,407 as train.py logs params/reward.
  from benchmarks import layers
  for name, module, kind, params in [('kan_pred', 'reward', 'kan', 670_955),
                                     ('baseline', 'reward', 'mlp', 721_407),
                                     ('fkan_ac', 'actor', 'fastkan', 807_318)]:
    row = layers.run_one(name, module, rows=4, repeats=1)
    assert row['kind'] == kind and row['median_s'] > 0 and len(row['times_s']) == 1, name
    assert row['params'] == params, (name, row['params'])


def test_solver_trips_counts_every_worlds_trips_at_every_physics_step():
  """solver_trips.py: one count per world and physics substep, within the solver's cap; the
  summary's batch is the slowest world of each step; jax.lax.while_loop is restored, also
  when the env fails."""
  import jax
  import envs
  from benchmarks import solver_trips
  env = envs.make('walker_walk', image_size=8)
  while_loop = jax.lax.while_loop
  counts = solver_trips.trips(env, 'random', num_envs=2, num_steps=2)
  assert jax.lax.while_loop is while_loop
  assert counts.shape == (2 * env.action_repeat * env.n_substeps, 2)
  assert 1 <= counts.max() <= env.mj_model.opt.iterations
  assert solver_trips.summary(np.array([[1, 3], [2, 2]]), 4) == {
      'physics_steps': 2, 'batch_trips_mean': 2.5, 'world_trips_mean': 2.0,
      'batch_trips_histogram': [0, 0, 1, 1, 0]}

  class Broken:
    action_size, action_repeat = 1, 1

    def reset_data(self, key):
      return key

    def physics_step(self, data, action):
      raise RuntimeError('no physics')
  with pytest.raises(RuntimeError, match='no physics'):
    solver_trips.trips(Broken(), 'zero', num_envs=1, num_steps=1)
  assert jax.lax.while_loop is while_loop


def test_mw_goal_view_measures_the_goal_ray_and_the_two_blind_hands():
  """mw_goal_view.py: the ray's segment in a box by the slab method; a hand that knows the
  goal's ray succeeds at least as often as one at the box's centre; a goal on the centre of
  its ray's segment counts, one 6 cm along the ray from it does not."""
  from benchmarks import mw_goal_view as gv
  lo, hi = np.zeros(3), np.ones(3)
  cam = np.array([-1.0, 0.5, 0.5])
  seg = gv.ray_segments(cam, np.array([[0.5, 0.5, 0.5], [0.5, 0.75, 0.5]]), lo, hi)
  np.testing.assert_allclose(seg[0], [1.0, 2.0])
  np.testing.assert_allclose(seg[1], [np.hypot(1.0, 1 / 6), 2 * np.hypot(1.0, 1 / 6)])  # slope 1/6
  box_lo, box_hi = np.asarray(gv.mw.GOAL_LOW), np.asarray(gv.mw.GOAL_HIGH)
  centre = (box_lo + box_hi) / 2
  far = np.array([3.0, centre[1], centre[2]])      # looks along x through the box's middle
  off = centre + np.array([0.06, 0.0, 0.0])
  v = gv.view(np.stack([centre, off]), far, 55.0, 0.02)
  assert v['success_ray_known_depth_unknown'] == 0.5      # the centre goal only
  assert v['success_goal_unknown_box_centre'] == 0.5
  np.testing.assert_allclose(v['ray_segment_m']['median'], box_hi[0] - box_lo[0])
  np.testing.assert_allclose(v['sphere_diameter_px_median'],
                             np.median([0.04 * 55.0 / (3.0 - x) for x in (centre[0], off[0])]))
  from envs import render_primitives
  scene = render_primitives.make_scene(gv.mw.build_model(), 'corner2', 'ellipsoid')
  cam, focal = gv.camera(scene, 64)
  np.testing.assert_allclose(focal, 32 / np.tan(np.radians(60) / 2), rtol=1e-6)  # fovy 60
  out = gv.view(np.random.default_rng(0).uniform(box_lo, box_hi, (500, 3)), cam, focal, 0.02)
  assert out['success_ray_known_depth_unknown'] > out['success_goal_unknown_box_centre'] > 0
  assert 0 < out['ray_segment_m']['p10'] <= out['ray_segment_m']['p90'] <= np.linalg.norm(
      box_hi - box_lo)


def test_mw_reach_probe_splits_the_closest_miss_along_and_across_the_camera_ray():
  """mw_reach_probe.py: at each episode's closest approach, the error's part along the ray
  from the camera through the goal and the part across it; success = within the radius."""
  from benchmarks import mw_reach_probe as probe
  camera, goal = np.zeros(3), np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
  tcp = np.array([[[0.5, 0.0, 1.0], [0.03, 0.0, 1.04], [0.2, 0.0, 1.0]],    # closest: step 1
                  [[0.0, 1.10, 0.0], [0.0, 1.08, 0.01], [0.0, 1.2, 0.0]]])  # along y, 8 cm
  parts = probe.split_errors(tcp, goal, camera)
  np.testing.assert_allclose(parts['distance'], [0.05, np.hypot(0.08, 0.01)])
  np.testing.assert_allclose(parts['along'], [0.04, 0.08])
  np.testing.assert_allclose(parts['across'], [0.03, 0.01], atol=1e-12)
  out = probe.summary(parts, 0.06)
  assert out['episodes'] == 2 and out['success'] == 0.5
  assert out['failed']['along_cm'] == {'median': 8.0, 'p90': 8.0}
  assert out['failed']['across_cm']['median'] == 1.0
  assert out['all']['distance_cm']['median'] == round(100 * (0.05 + np.hypot(0.08, 0.01)) / 2, 2)
  none_failed = probe.summary({k: v[:1] for k, v in parts.items()}, 0.06)
  assert none_failed['success'] == 1.0 and none_failed['failed']['along_cm']['median'] is None


def test_mw_reach_probe_refuses_what_it_cannot_probe(tmp_path):
  """A logdir without config.json, a walker run and a run without checkpoints: one line each,
  and nothing is created in the logdir."""
  from benchmarks import mw_reach_probe as probe
  from mjx_kandreamer import config
  with pytest.raises(SystemExit):
    probe.main([str(tmp_path / 'none')])
  for task in ('walker_walk', 'metaworld_reach'):
    logdir = tmp_path / task
    logdir.mkdir()
    cfg = config.load('smoke', [f'env.task={task}'])
    (logdir / 'config.json').write_text(config.to_json(cfg, code=[]))
    expected = 'not metaworld_reach' if task == 'walker_walk' else 'no checkpoint'
    with pytest.raises(SystemExit, match=expected):
      probe.restore_policy(str(logdir))
    assert os.listdir(logdir) == ['config.json']
