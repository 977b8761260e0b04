import atexit
import os
import shutil
import sys
import tempfile

import numpy as np
import pytest

# MuJoCo's own renderer is the reference for ours; on a CPU-only machine it runs on Mesa EGL.
os.environ.setdefault('MUJOCO_GL', 'egl')
# Tests run on the CPU (CI has no GPU); keep XLA from grabbing every core for compilation.
os.environ.setdefault('JAX_PLATFORMS', 'cpu')
# Runs that name no --compile-cache fill a cache of this session, never the user's own
# (~/.cache/mjx-kandreamer/xla or $JAX_COMPILATION_CACHE_DIR).
os.environ['JAX_COMPILATION_CACHE_DIR'] = tempfile.mkdtemp(prefix='mjx-kandreamer-tests-xla-')
atexit.register(shutil.rmtree, os.environ['JAX_COMPILATION_CACHE_DIR'], True)
# Halves XLA:CPU compile time (the suite is compile bound) for ~25% slower execution.
os.environ.setdefault('XLA_FLAGS', '--xla_backend_optimization_level=0')
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# Adds the fusion emitters' flag where jaxlib knows it (envs.CPU_FLAG), before any test starts a
# JAX backend.
import envs  # noqa: E402,F401


@pytest.fixture(scope='session')
def walker_frames():
  """Real walker_walk data: 4 environments x 17 agent steps of a sine gait, 64x64 pixels,
  batch-major dict of numpy arrays [4, 17, ...] (as the replay hands them to the agent)."""
  import envs
  from envs import collect
  env = envs.make('walker_walk', image_size=64)
  data, _, _, _ = collect.collect(env, collect.make_policy('sine', env.action_size), 4, 17, seed=3)
  return {k: np.swapaxes(v, 0, 1) for k, v in data.items() if k != 'episode_return'}
