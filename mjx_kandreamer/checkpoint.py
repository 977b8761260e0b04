"""Checkpoints of the whole TrainState with orbax-checkpoint's CheckpointManager.

`save` writes the state and a small JSON of host-side counters, waits until the write is
complete (so a crash right after keeps it), and keeps the last `keep`. `restore` tries the
newest checkpoint first and falls back to older ones, with a warning, when one is truncated or
corrupt. A non-finite state is never saved (the loop refuses before calling `save`).

The state is stored as its non-empty leaves keyed by position (orbax cannot store zero-size
arrays, and mjx.Data has some); restoring fills them into a template state of the same
structure. The JSON records the state's structure (a digest of its leaves' shapes and dtypes), so a
config whose state differs (model sizes, module kinds, ...) fails with `StateMismatch`
before any array is read, instead of looking like a corrupt checkpoint.
"""

from __future__ import annotations

import hashlib
import os
import warnings

import jax
import orbax.checkpoint as ocp


class StateMismatch(ValueError):
  """The checkpoint holds a state of another structure than the run's."""


def structure_digest(state) -> str:
  """A digest of the state's leaves' shapes and dtypes, in order. (Not of the tree's repr,
  which carries static values that change as a run goes on.)"""
  text = repr([(tuple(x.shape), str(x.dtype)) for x in jax.tree_util.tree_leaves(state)])
  return hashlib.sha256(text.encode()).hexdigest()[:16]


class Checkpointer:

  def __init__(self, directory: str, keep: int):
    self.directory = os.path.abspath(directory)
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    self.manager = ocp.CheckpointManager(self.directory, options=options)

  def steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def save(self, step: int, state, meta: dict):
    payload, leaves = _payload(state)
    meta = dict(meta, _leaves=len(leaves), _structure=structure_digest(state))
    self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(payload),
                                                    meta=ocp.args.JsonSave(meta)), force=True)
    self.manager.wait_until_finished()

  def restore(self, template):
    """(state, meta, step) of the newest readable checkpoint, or None if there is none.
    `template` is a state of the run's structure (its values are replaced). Raises
    StateMismatch where a checkpoint's recorded structure is not the template's."""
    payload, leaves = _payload(template)
    treedef = jax.tree_util.tree_structure(template)
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, payload)
    digest = structure_digest(template)
    for step in reversed(self.steps()):
      try:
        meta = dict(self.manager.restore(step, args=ocp.args.Composite(
            meta=ocp.args.JsonRestore())).meta)
        stored = (meta.pop('_leaves', len(leaves)), meta.pop('_structure', digest))
        if stored != (len(leaves), digest):
          raise StateMismatch(f'checkpoint {step} in {self.directory} holds a state of another '
                              'structure than this config gives (other model sizes or '
                              'module kinds, ...): it cannot be resumed with this config')
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract)))
        filled = [out.state[str(i)] if str(i) in out.state else leaf for i, leaf in enumerate(leaves)]
        return jax.tree_util.tree_unflatten(treedef, filled), meta, step
      except StateMismatch:
        raise
      except Exception as e:  # a truncated or corrupt checkpoint: fall back to the previous one
        warnings.warn(f'checkpoint {step} in {self.directory} is unreadable ({type(e).__name__}: '
                      f'{str(e)[:200]}); trying the previous one')
    return None

  def close(self):
    self.manager.close()


def _payload(state):
  leaves = jax.tree_util.tree_leaves(state)
  return {str(i): x for i, x in enumerate(leaves) if x.size > 0}, leaves
