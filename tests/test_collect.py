import numpy as np
import pytest

from envs import collect


def test_collect_writes_dataset(tmp_path, capsys):
  out = tmp_path / 'd.npz'
  # action_repeat 250: 4 agent steps per episode, so episodes finish within 10 steps.
  collect.main(['--num-envs', '2', '--steps', '10', '--image-size', '8', '--action-repeat', '250',
                '--policy', 'sine', '--out', str(out)])
  text = capsys.readouterr().out
  assert 'agent steps/s' in text and 'episodes finished' in text and 's compiling' in text
  data = np.load(out)
  assert data['image'].shape == (10, 2, 8, 8, 3) and data['image'].dtype == np.uint8
  assert data['action'].shape == (10, 2, 6)
  assert data['is_first'][0].all() and data['is_last'][4].all() and data['is_first'][5].all()
  assert np.all(data['reward'][data['is_first']] == 0)


def test_collect_rejects_bad_input(tmp_path):
  with pytest.raises(SystemExit):
    collect.main(['--num-envs', '0', '--out', str(tmp_path / 'x.npz')])
  with pytest.raises(ValueError, match='policy'):
    collect.make_policy('greedy', 6)
