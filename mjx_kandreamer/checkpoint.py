"""Checkpoints of the whole TrainState with orbax-checkpoint's CheckpointManager.

`save` writes the state and a small JSON of host-side counters synchronously (orbax's
asynchronous mode is off: `save` returns once the step is complete, so a crash right after
keeps it, and orbax never reports that wait as a slow "previous save"), then writes a
manifest of the step's files and their sizes, and keeps the last `keep`. Orbax writes a step
into a temporary folder and renames it when complete, so a kill during a save leaves no step
that restores wrong. `restore` tries the newest checkpoint first; one whose files do not
match its manifest, or that orbax cannot read, is moved aside into `<checkpoints>_corrupt/`
(never deleted), reported in one line, and the previous one is tried. A non-finite state is
never saved (the loop refuses before calling `save`).

The state is stored as its non-empty leaves keyed by position (orbax cannot store zero-size
arrays, and mjx.Data has some); restoring fills them into a template state of the same
structure. The JSON records the state's structure (a digest of its leaves' shapes and dtypes), so a
config whose state differs (model sizes, module kinds, ...) fails with `StateMismatch`
before any array is read, instead of looking like a corrupt checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time

import jax
import orbax.checkpoint as ocp


class StateMismatch(ValueError):
  """The checkpoint holds a state of another structure than the run's."""


def structure_digest(state) -> str:
  """A digest of the state's leaves' shapes and dtypes, in order. (Not of the tree's repr,
  which carries static values that change as a run goes on.)"""
  text = repr([(tuple(x.shape), str(x.dtype)) for x in jax.tree_util.tree_leaves(state)])
  return hashlib.sha256(text.encode()).hexdigest()[:16]


MANIFEST = 'manifest.json'


def _files(folder: str) -> dict:
  """{path relative to folder: size in bytes} of every file below `folder` but the manifest."""
  out = {}
  for root, _, names in os.walk(folder):
    for name in names:
      path = os.path.join(root, name)
      rel = os.path.relpath(path, folder)
      if not rel.startswith(MANIFEST):
        out[rel] = os.path.getsize(path)
  return out


def intact(folder: str) -> bool:
  """Whether a step folder's files are those its manifest lists, with their sizes (True where
  the step has no manifest: orbax's own read decides then)."""
  path = os.path.join(folder, MANIFEST)
  if not os.path.isfile(path):
    return True
  try:
    with open(path) as f:
      return json.load(f) == _files(folder)
  except ValueError:
    return False


class Checkpointer:

  def __init__(self, directory: str, keep: int):
    self.directory = os.path.abspath(directory)
    self.options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                                enable_async_checkpointing=False)
    self.manager = ocp.CheckpointManager(self.directory, options=self.options)
    self.seconds = 0.0              # wall seconds this process has spent in save()

  def steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def save(self, step: int, state, meta: dict):
    t0 = time.time()
    payload, leaves = _payload(state)
    meta = dict(meta, _leaves=len(leaves), _structure=structure_digest(state))
    self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(payload),
                                                    meta=ocp.args.JsonSave(meta)), force=True)
    folder = self._folder(step)
    if os.path.isdir(folder):
      files, tmp = _files(folder), os.path.join(folder, MANIFEST + '.tmp')
      with open(tmp, 'w') as f:
        json.dump(files, f)
      os.replace(tmp, os.path.join(folder, MANIFEST))
    self.seconds += time.time() - t0

  def _folder(self, step: int) -> str:
    return os.path.join(self.directory, str(step))

  def move_aside(self, step: int, why: str):
    """Moves a corrupt step into <directory>_corrupt/ and says so in one line."""
    dest_root = self.directory + '_corrupt'
    os.makedirs(dest_root, exist_ok=True)
    dest, n = os.path.join(dest_root, str(step)), 1
    while os.path.exists(dest):
      dest, n = os.path.join(dest_root, f'{step}.{n}'), n + 1
    shutil.move(self._folder(step), dest)
    print(f'checkpoint: step {step} is corrupt ({why}); moved to {dest}', file=sys.stderr,
          flush=True)
    self.manager.reload()

  def restore(self, template):
    """(state, meta, step) of the newest readable checkpoint, or None if there is none.
    `template` is a state of the run's structure (its values are replaced). Raises
    StateMismatch where a checkpoint's recorded structure is not the template's."""
    payload, leaves = _payload(template)
    treedef = jax.tree_util.tree_structure(template)
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, payload)
    digest = structure_digest(template)
    for step in reversed(self.steps()):
      if not intact(self._folder(step)):
        self.move_aside(step, 'its files differ from its manifest')
        continue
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
      except Exception as e:  # noqa: BLE001 - unreadable: move it aside, try the previous one
        self.move_aside(step, f'{type(e).__name__}: {str(e).splitlines()[0][:160]}')
    return None

  def close(self):
    self.manager.close()


def _payload(state):
  leaves = jax.tree_util.tree_leaves(state)
  return {str(i): x for i, x in enumerate(leaves) if x.size > 0}, leaves
