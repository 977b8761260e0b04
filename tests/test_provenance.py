"""The commit a run records in config.json (`code`): from a checkout (a throwaway repository
here), from a git archive, and the stretches of a resumed run."""

import os
import shutil
import subprocess
import tarfile

import pytest

from mjx_kandreamer import provenance

HAS_GIT = shutil.which('git') is not None
needs_git = pytest.mark.skipif(not HAS_GIT, reason='git is not installed')


def _git(root, *args):
  env = dict(os.environ, GIT_AUTHOR_NAME='t', GIT_AUTHOR_EMAIL='t@t', GIT_COMMITTER_NAME='t',
             GIT_COMMITTER_EMAIL='t@t')
  return subprocess.run(['git', '-C', str(root), *args], capture_output=True, text=True,
                        check=True, env=env).stdout.strip()


@pytest.fixture
def repo(tmp_path, monkeypatch):
  """A committed checkout with a program file and a file outside the program, as ROOT."""
  root = tmp_path / 'repo'
  (root / 'mjx_kandreamer').mkdir(parents=True)
  (root / 'mjx_kandreamer' / 'a.py').write_text('x = 1\n')
  (root / 'notes.md').write_text('notes\n')
  _git(root, 'init', '-q')
  _git(root, 'add', '-A')
  _git(root, 'commit', '-qm', 'first')
  monkeypatch.setattr(provenance, 'ROOT', str(root))
  return root


@needs_git
def test_a_checkout_names_its_head_and_whether_the_program_differs(repo):
  head = _git(repo, 'rev-parse', 'HEAD')
  assert provenance.code_version() == {'commit': head, 'dirty': False}
  (repo / 'notes.md').write_text('edited\n')                      # outside the program
  assert provenance.code_version()['dirty'] is False
  (repo / 'mjx_kandreamer' / 'a.py').write_text('x = 2\n')
  assert provenance.code_version() == {'commit': head, 'dirty': True}
  _git(repo, 'checkout', '-q', '--', 'mjx_kandreamer/a.py')
  (repo / 'configs').mkdir()
  (repo / 'configs' / 'new.toml').write_text('')                 # untracked, yet run
  assert provenance.code_version()['dirty'] is True


@needs_git
def test_a_worktree_names_its_own_head(repo, tmp_path, monkeypatch):
  # A linked worktree's .git is a file, not a folder.
  _git(repo, 'worktree', 'add', '-q', '-b', 'other', str(tmp_path / 'wt'))
  (tmp_path / 'wt' / 'mjx_kandreamer' / 'a.py').write_text('x = 3\n')
  _git(tmp_path / 'wt', 'commit', '-qam', 'second')
  monkeypatch.setattr(provenance, 'ROOT', str(tmp_path / 'wt'))
  assert provenance.code_version() == {'commit': _git(tmp_path / 'wt', 'rev-parse', 'HEAD'),
                                       'dirty': False}


@needs_git
def test_without_git_or_a_checkout_the_commit_is_unknown(repo, tmp_path, monkeypatch):
  monkeypatch.setenv('PATH', '')
  assert provenance.code_version() == {'commit': None, 'dirty': None}
  monkeypatch.undo()
  monkeypatch.setattr(provenance, 'ROOT', str(tmp_path))           # no .git
  assert provenance.code_version() == {'commit': None, 'dirty': None}
  assert provenance.short(provenance.code_version()) == 'unknown'


@needs_git
@pytest.mark.skipif(not os.path.exists(os.path.join(provenance.ROOT, '.git')),
                    reason="the project's own code is not a git checkout")
def test_an_archive_of_a_commit_names_that_commit(tmp_path):
  # .gitattributes marks provenance.py export-subst: `git archive` writes the commit into it,
  # so a copy of the code without .git (a GPU machine's) still records what it runs.
  archive = tmp_path / 'code.tar'
  root = provenance.ROOT
  subprocess.run(['git', '-C', root, 'archive', '-o', str(archive), 'HEAD',
                  'mjx_kandreamer/provenance.py'], check=True)
  with tarfile.open(archive) as tar:
    text = tar.extractfile('mjx_kandreamer/provenance.py').read().decode()
  namespace = {'__file__': str(tmp_path / 'mjx_kandreamer' / 'provenance.py')}
  exec(compile(text, 'provenance.py', 'exec'), namespace)
  head = _git(root, 'rev-parse', 'HEAD')
  assert namespace['ARCHIVE_COMMIT'] == head
  assert namespace['code_version']() == {'commit': head, 'dirty': None}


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
  assert provenance.short(edited[-1]) == 'bbbbbbb+edits'


def test_a_failed_resume_is_replaced_and_an_old_run_starts_unknown():
  a = {'commit': 'a' * 40, 'dirty': False}
  b = {'commit': 'b' * 40, 'dirty': False}
  failed = provenance.segments([dict(a, from_env_frames=0)], b, 50_000)   # stopped compiling
  assert provenance.segments(failed, a, 50_000) == [dict(a, from_env_frames=0)]
  assert provenance.segments(failed, b, 50_000) == failed
  # A run whose config.json predates the record: its frames before the resume are unknown.
  assert provenance.segments(None, a, 120_000) == [
      {'commit': None, 'dirty': None, 'from_env_frames': 0}, dict(a, from_env_frames=120_000)]
