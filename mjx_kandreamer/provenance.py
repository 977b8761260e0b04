"""The commit of the code a run trains with, as its config.json records it (`code`).

From a git checkout: `git rev-parse HEAD`, and whether the files the program runs
(mjx_kandreamer/, envs/, configs/, train.py) differ from it, untracked ones included. From a
`git archive` of a commit (no .git): the commit git wrote into ARCHIVE_COMMIT (.gitattributes
marks this file export-subst), with `dirty` unknown. Where neither answers (an installed copy
in site-packages, git missing or refusing the folder): commit None.
"""

import os
import subprocess

ARCHIVE_COMMIT = '$Format:%H$'
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROGRAM = ('mjx_kandreamer', 'envs', 'configs', 'train.py')


def _git(*args) -> str | None:
  try:
    out = subprocess.run(['git', '--no-optional-locks', '-C', ROOT, *args], capture_output=True,
                         text=True, timeout=20)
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
  status = _git('status', '--porcelain', '--untracked-files=normal', '--', *PROGRAM)
  return {'commit': commit, 'dirty': None if status is None else bool(status)}


def short(version: dict) -> str:
  """'605b065', '605b065+edits' (the program differed from its commit), or 'unknown'."""
  return (version.get('commit') or 'unknown')[:7] + ('+edits' if version.get('dirty') else '')


def segments(previous: list | None, version: dict, env_frames: int) -> list:
  """config.json's `code`: [{commit, dirty, from_env_frames}], one stretch per change of commit
  or of the dirty flag (two different sets of edits on one commit read as one). A stretch
  starting where the last one started replaces it (a resume that failed before training); a
  run older than the record starts with an unknown stretch from frame 0."""
  out = list(previous or [])
  if not out and env_frames > 0:
    out.append({'commit': None, 'dirty': None, 'from_env_frames': 0})
  if out and out[-1].get('from_env_frames') == env_frames:
    out.pop()
  same = lambda part: {k: part.get(k) for k in version} == version
  if not out or not same(out[-1]):
    out.append(dict(version, from_env_frames=int(env_frames)))
  return out
