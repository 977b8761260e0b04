"""Checkpointer: the newest readable checkpoint, a fall-back past a corrupt one, and a clear
error for a state of another structure."""

import os

import jax.numpy as jnp
import numpy as np
import pytest

from mjx_kandreamer import checkpoint


def test_restore_falls_back_past_corrupt_and_refuses_another_structure(tmp_path, capsys):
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
  # The newest checkpoint's arrays lost: it is moved aside, said in one line, and the one
  # before is restored.
  for root, _, files in os.walk(os.path.join(str(tmp_path), '2')):
    if 'state' in root:
      for f in files:
        os.remove(os.path.join(root, f))
  state, meta, step = ckpt.restore(template)
  assert (step, meta) == (1, {'frames': 1})
  err = capsys.readouterr().err
  assert err.count('\n') == 1 and 'checkpoint: step 2 is corrupt' in err
  assert os.path.isdir(str(tmp_path) + '_corrupt/2') and ckpt.steps() == [1]


def test_a_step_orbax_cannot_read_is_moved_aside_and_a_half_written_one_is_never_read(tmp_path,
                                                                                     capsys):
  # Without a manifest to compare (a step saved before manifests), orbax's read decides. A save
  # killed midway leaves only orbax's temporary folder, which no restore lists.
  ckpt = checkpoint.Checkpointer(str(tmp_path), keep=3)
  template = {'a': jnp.ones(3)}
  ckpt.save(1, template, {'frames': 1})
  ckpt.save(2, {'a': jnp.full(3, 2.0)}, {'frames': 2})
  os.remove(os.path.join(str(tmp_path), '2', checkpoint.MANIFEST))
  for root, _, files in os.walk(os.path.join(str(tmp_path), '2', 'state')):
    for f in files:
      os.remove(os.path.join(root, f))
  os.makedirs(os.path.join(str(tmp_path), '3.orbax-checkpoint-tmp-1', 'state'))
  ckpt = checkpoint.Checkpointer(str(tmp_path), keep=3)
  assert ckpt.steps() == [1, 2]
  state, meta, step = ckpt.restore(template)
  assert (step, meta) == (1, {'frames': 1})
  assert capsys.readouterr().err.count('checkpoint: step 2 is corrupt') == 1


def test_a_save_is_complete_when_it_returns_and_orbax_reports_no_wait(tmp_path, monkeypatch,
                                                                        caplog):
  """Saves are synchronous: each step is on disk, manifest and all, when save() returns, and
  orbax's warning for a long wait on a previous save (which an asynchronous save followed by
  an explicit wait set off at every later save of a run) never fires, here with its threshold
  lowered to 1 ms."""
  import orbax.checkpoint as ocp
  monkeypatch.setattr(ocp.checkpoint_manager, '_WAIT_FOR_PREV_SAVE_WARNING_THRESHOLD_SECS', 1e-3)
  ckpt = checkpoint.Checkpointer(str(tmp_path), keep=2)
  state = {'a': jnp.arange(2_000_000, dtype=jnp.float32), 'b': jnp.ones((3, 3))}
  with caplog.at_level('WARNING'):
    for step in (1, 2, 3):
      ckpt.save(step, state, {'frames': step})
      folder = os.path.join(str(tmp_path), str(step))
      assert os.path.isfile(os.path.join(folder, checkpoint.MANIFEST))
      assert checkpoint.intact(folder)
  assert not [r for r in caplog.records if 'previous save' in r.getMessage()]
  assert ckpt.steps() == [2, 3]
  restored, meta, step = ckpt.restore(state)
  assert (step, meta) == (3, {'frames': 3})
  np.testing.assert_array_equal(restored['a'], state['a'])
