"""The commit a run records in config.json (`code`): from the checkout, from a git archive,
and the stretches of a resumed run."""

import os
import shutil
import subprocess
import tarfile

import pytest

from mjx_kandreamer import provenance

ROOT = provenance.ROOT
HAS_GIT = shutil.which('git') is not None and os.path.exists(os.path.join(ROOT, '.git'))


def _git(*args):
  return subprocess.run(['git', '-C', ROOT, *args], capture_output=True, text=True,
                        check=True).stdout.strip()


@pytest.mark.skipif(not HAS_GIT, reason='not a git checkout')
def test_a_checkout_names_its_head_and_whether_the_program_differs():
  version = provenance.code_version()
  assert version['commit'] == _git('rev-parse', 'HEAD')
  changed = _git('status', '--porcelain', '--untracked-files=no', '--', *provenance.PROGRAM)
  assert version['dirty'] is bool(changed)


@pytest.mark.skipif(not HAS_GIT, reason='not a git checkout')
def test_an_archive_of_a_commit_names_that_commit(tmp_path):
  # .gitattributes marks provenance.py export-subst: `git archive` writes the commit into it,
  # so a copy of the code without .git (a GPU machine's) still records what it runs.
  archive = tmp_path / 'code.tar'
  subprocess.run(['git', '-C', ROOT, 'archive', '-o', str(archive), 'HEAD',
                  'mjx_kandreamer/provenance.py'], check=True)
  with tarfile.open(archive) as tar:
    text = tar.extractfile('mjx_kandreamer/provenance.py').read().decode()
  namespace = {'__file__': str(tmp_path / 'mjx_kandreamer' / 'provenance.py')}
  exec(compile(text, 'provenance.py', 'exec'), namespace)
  assert namespace['ARCHIVE_COMMIT'] == _git('rev-parse', 'HEAD')
  assert namespace['code_version']() == {'commit': _git('rev-parse', 'HEAD'), 'dirty': None}


def test_a_resume_on_other_code_adds_a_stretch_from_its_frames():
  a = {'commit': 'a' * 40, 'dirty': False}
  b = {'commit': 'b' * 40, 'dirty': False}
  first = provenance.segments(None, a, 0)
  assert first == [dict(a, from_env_frames=0)]
  assert provenance.segments(first, a, 50_000) == first                # same code: unchanged
  both = provenance.segments(first, b, 50_000)
  assert both == [dict(a, from_env_frames=0), dict(b, from_env_frames=50_000)]
  edited = provenance.segments(both, dict(b, dirty=True), 90_000)      # edited files count
  assert len(edited) == 3 and edited[-1] == dict(b, dirty=True, from_env_frames=90_000)
