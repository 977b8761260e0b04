"""The commit of the code a run trains with, as its config.json records it (`code`).

From a git checkout: `git rev-parse HEAD`, and whether the tracked files the program runs
(mjx_kandreamer/, envs/, configs/, train.py) differ from it. From a `git archive` of a commit
(no .git): the commit git wrote into ARCHIVE_COMMIT (.gitattributes marks this file
export-subst), with `dirty` unknown. Elsewhere: commit None.
"""

import os
import subprocess

ARCHIVE_COMMIT = '$Format:%H$'
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROGRAM = ('mjx_kandreamer', 'envs', 'configs', 'train.py')


def _git(*args) -> str | None:
  try:
    out = subprocess.run(['git', '-C', ROOT, *args], capture_output=True, text=True, timeout=20)
  except (OSError, subprocess.TimeoutExpired):
    return None
  return out.stdout.strip() if out.returncode == 0 else None


def code_version() -> dict:
  """{'commit': 40 hex digits or None, 'dirty': bool, or None where it cannot be known}."""
  if not ARCHIVE_COMMIT.startswith('$'):
    return {'commit': ARCHIVE_COMMIT, 'dirty': None}
  if not os.path.exists(os.path.join(ROOT, '.git')):
    return {'commit': None, 'dirty': None}
  commit = _git('rev-parse', 'HEAD')
  if commit is None:
    return {'commit': None, 'dirty': None}
  status = _git('status', '--porcelain', '--untracked-files=no', '--', *PROGRAM)
  return {'commit': commit, 'dirty': None if status is None else bool(status)}


def segments(previous: list | None, version: dict, env_frames: int) -> list:
  """config.json's `code`: the code of each stretch of the run, [{commit, dirty, from_env_frames}];
  a resume on other code (or a changed working tree) adds a stretch from its frames."""
  out = list(previous or [])
  here = dict(version, from_env_frames=int(env_frames))
  if not out or {k: out[-1].get(k) for k in version} != version:
    out.append(here)
  return out
