"""Checkpointer: the newest readable checkpoint, a fall-back past a corrupt one, and a clear
error for a state of another structure."""

import os
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import checkpoint


def test_restore_falls_back_past_corrupt_and_refuses_another_structure(tmp_path):
  ckpt = checkpoint.Checkpointer(str(tmp_path), keep=3)
  template = {'a': jnp.ones(3), 'b': jnp.zeros((2, 2)), 'empty': jnp.zeros((0,))}
  ckpt.save(1, template, {'frames': 1})
  ckpt.save(2, {'a': jnp.full(3, 2.0), 'b': jnp.ones((2, 2)), 'empty': jnp.zeros((0,))},
            {'frames': 2})
  state, meta, step = ckpt.restore(template)
  assert (step, meta) == (2, {'frames': 2})
  np.testing.assert_array_equal(state['a'], [2.0, 2.0, 2.0])
  with pytest.raises(checkpoint.StateMismatch, match='another structure'):
    ckpt.restore({'a': jnp.ones(4), 'b': jnp.zeros((2, 2)), 'empty': jnp.zeros((0,))})
  with pytest.raises(checkpoint.StateMismatch):
    ckpt.restore({'a': jnp.ones(3), 'b': jnp.zeros((2, 2))})
  # The newest checkpoint's arrays lost: it warns and restores the one before.
  for root, _, files in os.walk(os.path.join(str(tmp_path), '2')):
    if 'state' in root:
      for f in files:
        os.remove(os.path.join(root, f))
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter('always')
    state, meta, step = ckpt.restore(template)
  assert (step, meta) == (1, {'frames': 1})
  assert any('unreadable' in str(w.message) for w in caught)
