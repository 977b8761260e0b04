"""Writes docs/render_vs_mujoco.png: our JAX frames | MuJoCo's frames, for a few random states.

python docs/render_compare.py   (needs the test extra and MUJOCO_GL=egl on a headless machine)
"""
import os
import sys

os.environ.setdefault('MUJOCO_GL', 'egl')
sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..'))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'tests'))

import numpy as np
from PIL import Image

from test_render import reference_pairs

pairs = reference_pairs(num_states=4, seed=1)
rows = [np.concatenate([o, np.full((64, 2, 3), 255, np.uint8), r], axis=1) for o, r, _, _ in pairs]
grid = np.concatenate([np.concatenate(rows[:2], axis=1), np.concatenate(rows[2:], axis=1)], axis=0)
img = Image.fromarray(grid).resize((grid.shape[1] * 3, grid.shape[0] * 3), Image.NEAREST)
out = os.path.join(os.path.dirname(__file__), 'render_vs_mujoco.png')
img.save(out)
print('wrote', out)
