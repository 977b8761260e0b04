"""Environments: `envs.make(name, **options)` builds a pixel-observed MJX task.

Each task is an `envs.base.PixelEnv` subclass in its own file (the episode protocol the loop
relies on is written once there) and a line in _TASKS. A config passes a task its own options
from the table named after that file, [env.walker] or [env.metaworld_reach]
(`options_table`).
"""

import contextlib
import importlib.metadata
import inspect
import io
import os
import re
import sys

CPU_FLAG = '--xla_cpu_use_fusion_emitters=false'
FLAG_LAST_JAXLIB = (0, 10)              # jaxlib 0.11 dropped the flag, and XLA aborts on it


def jaxlib_knows_cpu_flag(version: str) -> bool:
  """Whether jaxlib `version` ('0.10.2') accepts CPU_FLAG: XLA ends the process at startup on
  a flag it does not know, so the flag is set only for the versions that have it."""
  return tuple(int(p) for p in re.findall(r'\d+', version)[:2]) <= FLAG_LAST_JAXLIB


JAXLIB_VERSION = importlib.metadata.version('jaxlib')
CPU_FLAG_KNOWN = jaxlib_knows_cpu_flag(JAXLIB_VERSION)


def _set_cpu_flag() -> bool:
  """Adds CPU_FLAG to XLA_FLAGS where the installed jaxlib knows it, unless the user's
  XLA_FLAGS names that flag already; returns whether XLA will see it (no JAX backend started
  before this import). XLA:CPU's fusion emitters compile MJX kinematics of a many-body tree
  into slow code (the Sawyer's 34 bodies: 316 ms a call with them, 0.88 ms without); the flag
  changes only the CPU backend."""
  flags = os.environ.get('XLA_FLAGS', '')
  if '--xla_cpu_use_fusion_emitters' in flags:
    return CPU_FLAG in flags
  if not CPU_FLAG_KNOWN:
    return False
  os.environ['XLA_FLAGS'] = f'{flags} {CPU_FLAG}'.strip()
  try:
    from jax._src import xla_bridge     # no public API says whether a backend has started
    return not xla_bridge.backends_are_initialized()
  except (ImportError, AttributeError):
    return True


CPU_FLAG_SET = _set_cpu_flag()          # train.py imports envs before JAX starts a backend


def _import_mjx_quietly():
  """Imports MuJoCo MJX, dropping the two lines it prints when its optional Warp backend is not
  installed ("Failed to import warp: No module named 'warp'", and mujoco_warp's): this project
  uses MJX's JAX backend. Anything else MJX prints is passed on."""
  out = io.StringIO()
  with contextlib.redirect_stdout(out):
    import mujoco.mjx  # noqa: F401  (imported for its side effect: loaded once, quietly)
  for line in out.getvalue().splitlines():
    if not re.fullmatch(r"Failed to import (mujoco_)?warp: No module named '(mujoco_)?warp'", line):
      print(line, file=sys.stdout)


_import_mjx_quietly()

from envs.metaworld_reach import MetaWorldReach  # noqa: E402
from envs.walker import Walker  # noqa: E402

_TASKS = {
    'walker_stand': (Walker, {'task': 'stand'}),
    'walker_walk': (Walker, {'task': 'walk'}),
    'walker_run': (Walker, {'task': 'run'}),
    'metaworld_reach': (MetaWorldReach, {}),
}


def names():
  return sorted(_TASKS)


def options_table(name: str) -> str:
  """The config table under [env] that holds task `name`'s options: the name of the file in
  envs/ that defines its class (walker, metaworld_reach). ValueError for an unknown task."""
  if name not in _TASKS:
    raise ValueError(f'unknown environment {name!r}; known: {", ".join(names())}')
  return _TASKS[name][0].__module__.rsplit('.', 1)[-1]


def make(name: str, **options):
  """Builds the environment `name` (walker_walk, walker_stand, walker_run, metaworld_reach).

  Options (keyword only): action_repeat=2, image_size=64, camera='side', shadows=True,
  reflection=True, supersample=1, solver_iterations=10, ls_iterations=4 (None: the model's
  own, MuJoCo's 100 and 50), matmul_precision='highest' (None: JAX's default, TF32 on GPUs),
  render_backend='auto' (envs/render_pallas.py's kernel on a GPU, envs/render.py elsewhere;
  'xla' or 'pallas' force one). metaworld_reach takes the same options but supersample, with
  camera='corner2', reflection=False and mesh_fit='ellipsoid' | 'capsule' | 'box' (envs/metaworld_reach.py).
  """
  if name not in _TASKS:
    raise ValueError(f'unknown environment {name!r}; known: {", ".join(names())}')
  cls, fixed = _TASKS[name]
  allowed = set(inspect.signature(cls.__init__).parameters) - {'self'} - set(fixed)
  unknown = sorted(set(options) - allowed)
  if unknown:
    raise TypeError(f'unknown option(s) for {name}: {", ".join(unknown)}; '
                    f'known: {", ".join(sorted(allowed))}')
  return cls(**fixed, **options)
