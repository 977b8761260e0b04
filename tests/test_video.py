"""Report videos: the open-loop grid by hand, GIFs read back, and Agent.openloop's contract."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from mjx_kandreamer import agent as agent_lib
from mjx_kandreamer import config, video


def test_openloop_grid_by_hand():
  true = np.zeros((2, 3, 4, 5, 3), np.uint8)
  model = np.full((2, 3, 4, 5, 3), 255, np.uint8)
  model[1] = 0                                      # second sequence: a perfect prediction
  grid = video.openloop_grid(true, model)
  assert grid.shape == (3, 12, 10, 3) and grid.dtype == np.uint8
  assert (grid[:, :4] == 0).all()                   # true row
  assert (grid[:, 4:8, :5] == 255).all() and (grid[:, 4:8, 5:] == 0).all()   # model row
  assert (grid[:, 8:, :5] == 255).all()             # error (1 - 0 + 1) / 2 = 1
  assert (grid[:, 8:, 5:] == 128).all()             # exact prediction: grey (0.5 -> 128)
  with pytest.raises(ValueError, match=r'\[B, T, H, W, 3\]'):
    video.openloop_grid(true[0], model[0])


def test_write_gif_round_trip(tmp_path):
  rng = np.random.default_rng(0)
  frames = rng.integers(0, 256, (6, 16, 20, 3), dtype=np.uint8)
  path = tmp_path / 'a.gif'
  video.write_gif(str(path), frames, fps=10)
  with Image.open(path) as im:
    assert im.size == (20, 16) and im.n_frames == 6
    assert im.info['duration'] == 100 and im.info['loop'] == 0
  with pytest.raises(ValueError, match='uint8'):
    video.write_gif(str(tmp_path / 'b.gif'), frames.astype(np.float32))


def test_openloop_observes_then_imagines_from_actions(walker_frames):
  cfg = config.load('smoke')
  agent = agent_lib.Agent(cfg, 6)
  params = jax.jit(agent.init_params)(jax.random.PRNGKey(0))
  m = cfg.model
  batch = {k: jnp.asarray(v[:2, :13]) for k, v in walker_frames.items()}
  batch['reward'] = batch['reward'].astype(jnp.float32)
  batch['deter'] = jnp.zeros((2, 13, m.deter))
  batch['stoch'] = jnp.zeros((2, 13, m.stoch, m.classes))
  run = jax.jit(agent.openloop, static_argnums=3)
  key = jax.random.PRNGKey(1)
  true, model = run(params, batch, key, 5)
  assert true.shape == model.shape == (2, 12, 64, 64, 3) and model.dtype == jnp.uint8
  np.testing.assert_array_equal(true, batch['image'][:, 1:])
  # Other actions after the context change the imagined frames only; other images after the
  # context change nothing (the model no longer looks at them).
  other_actions = dict(batch, action=batch['action'].at[:, 6:].set(-batch['action'][:, 6:]))
  _, model_a = run(params, other_actions, key, 5)
  np.testing.assert_array_equal(model_a[:, :5], model[:, :5])
  assert (np.asarray(model_a[:, 5:]) != np.asarray(model[:, 5:])).any()
  other_images = dict(batch, image=batch['image'].at[:, 6:].set(0))
  _, model_i = run(params, other_images, key, 5)
  np.testing.assert_array_equal(model_i, model)
  with pytest.raises(ValueError, match='context 12'):
    agent.openloop(params, batch, key, 12)


def test_train_writes_both_videos_from_the_replay(walker_frames, tmp_path, capsys):
  from mjx_kandreamer import trainer
  from mjx_kandreamer import loop, replay as replay_lib
  cfg = config.load('smoke')
  agent = agent_lib.Agent(cfg, 6)
  params = jax.jit(agent.init_params)(jax.random.PRNGKey(0))
  m = cfg.model
  replay = replay_lib.create(4, 20, 64, 6, m.deter, m.stoch)
  for t in range(17):
    step = {k: jnp.asarray(v[:, t]) for k, v in walker_frames.items()}
    step['deter'] = jnp.zeros((4, m.deter))
    step['stoch'] = jax.nn.one_hot(jnp.zeros((4, m.stoch), jnp.int32), m.classes)
    replay = replay_lib.add(replay, step)
  true, model = jax.jit(loop.make_openloop(agent, cfg))(params, replay, jax.random.PRNGKey(2))
  assert true.shape == (4, cfg.train.batch_length, 64, 64, 3)
  eval_frames = np.asarray(walker_frames['image'][0])
  trainer.write_videos(str(tmp_path), 1200, eval_frames, np.asarray(true), np.asarray(model))
  with Image.open(tmp_path / 'videos' / 'openloop_000001200.gif') as im:
    assert im.size == (4 * 64, 3 * 64) and im.n_frames == cfg.train.batch_length
  with Image.open(tmp_path / 'videos' / 'eval_000001200.gif') as im:
    assert im.size == (64, 64) and im.n_frames == 17
  # An unwritable video folder warns; training goes on.
  (tmp_path / 'blocked').write_text('')
  trainer.write_videos(str(tmp_path / 'blocked'), 80, eval_frames, np.asarray(true), np.asarray(model))
  assert 'could not write the videos' in capsys.readouterr().err


def test_openloop_context_is_checked_when_videos_are_on():
  with pytest.raises(config.ConfigError, match=r'run.openloop_context \(16\)'):
    config.load('smoke', ['run.openloop_context=16'])        # batch_length 16
  config.load('smoke', ['run.openloop_context=16', 'run.video_every=0'])
  with pytest.raises(config.ConfigError, match='run.video_every'):
    config.load('smoke', ['run.video_every=-1'])


def test_video_writer_writes_in_the_background_and_close_waits(tmp_path, capsys):
  from mjx_kandreamer import trainer
  rng = np.random.default_rng(0)
  episode = rng.integers(0, 256, (6, 64, 64, 3), dtype=np.uint8)
  pair = rng.integers(0, 256, (2, 2, 4, 64, 64, 3), dtype=np.uint8)
  writer = trainer.VideoWriter()
  for frames in (100, 200):
    writer.submit(str(tmp_path), frames, jnp.asarray(episode), jnp.asarray(pair[0]),
                  jnp.asarray(pair[1]))
  writer.submit(str(tmp_path), 300, episode.astype(np.float32), pair[0], pair[1])   # not uint8
  writer.close()
  names = sorted(p.name for p in (tmp_path / 'videos').iterdir())
  assert names == ['eval_000000100.gif', 'eval_000000200.gif',
                   'openloop_000000100.gif', 'openloop_000000200.gif']
  with Image.open(tmp_path / 'videos' / 'openloop_000000200.gif') as im:
    assert im.size == (2 * 64, 3 * 64) and im.n_frames == 4
  # A bad video on the writer's thread warns (it raises nothing the run could hear).
  assert 'could not write the videos' in capsys.readouterr().err
