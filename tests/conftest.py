import os
import sys

# MuJoCo's own renderer is the reference for ours; on a CPU-only machine it runs on Mesa EGL.
os.environ.setdefault('MUJOCO_GL', 'egl')
# Tests run on the CPU (CI has no GPU); keep XLA from grabbing every core for compilation.
os.environ.setdefault('JAX_PLATFORMS', 'cpu')
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
