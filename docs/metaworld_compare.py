"""Writes docs/metaworld_reach_vs_mujoco.png: our JAX frames | MuJoCo's frames of MetaWorld's
reach-v3, for eight of the recorded states of tests/fixtures/reach_v3_fixture.npz (corner2,
64x64, drawn as MetaWorld returns them: that camera is rolled, so the scene looks upside down).

XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python docs/metaworld_compare.py
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..'))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'tests'))

import numpy as np
from PIL import Image

import envs
from test_metaworld_reach import FIXTURE, frames_and_geoms

ref = dict(np.load(FIXTURE))
ours, _ = frames_and_geoms(envs.make('metaworld_reach'), ref)
pick = np.linspace(0, len(ours) - 1, 8).astype(int)
gap = np.full((64, 2, 3), 255, np.uint8)
pairs = [np.concatenate([ours[i], gap, ref['frames'][i], gap, gap], axis=1) for i in pick]
grid = np.concatenate([np.concatenate(pairs[:4], axis=1), np.concatenate(pairs[4:], axis=1)], axis=0)
img = Image.fromarray(grid).resize((grid.shape[1] * 3, grid.shape[0] * 3), Image.NEAREST)
out = os.path.join(os.path.dirname(__file__), 'metaworld_reach_vs_mujoco.png')
img.save(out)
print('wrote', out)
