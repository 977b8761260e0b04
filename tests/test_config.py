"""Configs: configs/baseline.toml declares every key once (type, comment, allowed values); every
config loads; bad keys, types, values and files fail naming the key."""

import json
import os

import pytest

import envs
from mjx_kandreamer import config, nets


def test_every_key_is_declared_once_with_a_comment():
  keys = config.schema()
  assert len(keys) > 100
  silent = [k for k, v in keys.items() if not v.comment]
  assert not silent, silent
  assert keys['train.batch_size'].type is int and keys['optim.lr'].type is float
  assert keys['model.cnn.mults'].type == tuple[int, ...]
  assert keys['impl.compute_dtype'].choices == ('bfloat16', 'float32')
  assert keys['env.walker.camera'].choices == ('side', 'back')
  assert keys['env.metaworld_reach.camera'].choices[0] == 'corner2'
  assert keys['model.reward.kind'].choices == ()         # the backbone table checks kinds


@pytest.mark.parametrize('name', config.available())
def test_every_config_loads_and_fits_its_backbones_and_task(name):
  cfg = config.load(name)
  nets.check_config(cfg)
  assert envs.options_table(cfg.env.task) in cfg.env
  assert cfg.name == name and cfg.description


def test_a_loaded_config_reads_as_attributes_and_is_read_only():
  cfg = config.load('fkan_pred')
  assert cfg.model.reward.kind == 'fastkan' and cfg.model['continue'].width == 30
  assert cfg.loss.continue_ == cfg.loss['continue'] == 1.0
  assert cfg.model.kan.grid_range == (-5.0, 5.0)
  with pytest.raises(AttributeError, match='read-only'):
    cfg.train.batch_size = 3
  with pytest.raises(AttributeError, match='no key'):
    cfg.train.batch_sise


@pytest.mark.parametrize('override,match', [
    ('train.batch_sise=3', "unknown config key 'train.batch_sise'; did you mean 'train.batch_size'"),
    ('env.walker.cam=back', "did you mean 'env.walker.camera'"),
    ('env.metaworld_reach.reflection=false', "unknown config key 'env.metaworld_reach.reflection'"),
    ('train.batch_size=1.5', 'train.batch_size: expected an integer'),
    ('train.batch_size=true', 'train.batch_size: expected an integer'),
    ('env.walker.shadows=1', 'env.walker.shadows: expected bool'),
    ('model.cnn.mults=[2, "a"]', r'model.cnn.mults\[1\]: expected an integer'),
    ('impl.compute_dtype=float16', "impl.compute_dtype: 'float16' is not one of bfloat16, float32"),
    ('env.walker.camera=corner2', "env.walker.camera: 'corner2' is not one of side, back"),
    ('env.metaworld_reach.camera=side', 'env.metaworld_reach.camera'),
    ('train=3', 'train: expected a table'),
    ('train.batch_size.x=1', 'train.batch_size is not a section'),
    ('batch_size', 'expected key=value'),
    ('model.deter=100', r'model.deter \(100\) must be divisible by model.blocks'),
])
def test_bad_overrides_name_the_key(override, match):
  with pytest.raises(config.ConfigError, match=match):
    config.load('baseline', [override])


@pytest.mark.parametrize('override,match', [
    ('model.cnn.decoder_blocks=3', r'model.cnn.decoder_blocks \(3\) must divide model.deter'),
    ('model.cnn.mults=[]', 'model.cnn.mults: must be a non-empty list'),
    ('model.cnn.depth=0', 'model.cnn.depth: must be >= 1'),
    ('model.kan.grid_range=[1.0]', r'model.kan.grid_range: must be \[low, high\]'),
    ('model.fastkan.grid_range=[2.0, -2.0]', 'model.fastkan.grid_range: must be'),
    ('model.kan.grid_size=0', 'model.kan.grid_size: must be >= 1'),
    ('model.fastkan.grid_size=1', 'model.fastkan.grid_size: must be >= 2'),
    ('model.kan.order=-1', 'model.kan.order: must be >= 0'),
    ('model.unimix=1.0', r'model.unimix: must be in \[0, 1\)'),
    ('model.twohot_bins=1', 'model.twohot_bins: must be >= 2'),
    ('env.action_repeat=0', 'env.action_repeat: must be >= 1'),
    ('env.image_size=0', 'env.image_size: must be >= 1'),
    ('train.replay_context=-1', 'train.replay_context: must be >= 0'),
    ('ac.imag_horizon=0', 'ac.imag_horizon: must be >= 1'),
])
def test_values_the_layers_would_reject_are_config_errors(override, match):
  """Caught before the model builds (at load; the decoder's block map by nets.check_config),
  with the key named, rather than as a traceback while it builds."""
  with pytest.raises(config.ConfigError, match=match):
    nets.check_config(config.load('baseline', [override]))


def test_overrides_take_toml_values_and_bare_words():
  cfg = config.load('baseline', ['optim.lr=1', 'impl.compute_dtype=float32',
                                 'model.cnn.mults=[2, 2, 2, 2]'])
  assert cfg.optim.lr == 1.0 and isinstance(cfg.optim.lr, float)
  assert cfg.impl.compute_dtype == 'float32' and cfg.model.cnn.mults == (2, 2, 2, 2)


@pytest.mark.parametrize('text,match', [
    ('description = "no base"\n', r'missing config key env.task \(and \d+ more\)'),
    ('base = "{other}"\n', 'circular base chain'),
    ('base = "baseline"\n[train\n', 'not valid TOML'),
    ('base = "baseline"\n[train.batch_size]\nx = 1\n', 'train.batch_size: expected a value, got a table'),
    ('base = "baseline"\nname = "x"\n', '"name" is not a key'),
])
def test_bad_files_name_the_file_and_key(tmp_path, text, match):
  path, other = tmp_path / 'a.toml', tmp_path / 'b.toml'
  path.write_text(text.format(other=other))
  other.write_text(f'base = "{path}"\n')                 # b names a back: a circle
  with pytest.raises(config.ConfigError, match=match):
    config.load(str(path))
  with pytest.raises(config.ConfigError, match="unknown config 'nope'"):
    config.load('nope')


def test_a_runs_config_json_loads_back_the_same(tmp_path):
  cfg = config.load('mw_reach_fkan_pred', ['run.seed=3'])
  path = tmp_path / 'config.json'
  path.write_text(config.to_json(cfg))
  back = config.load_run(str(path))
  assert back == cfg and back.name == 'mw_reach_fkan_pred'
  assert config.differences(cfg, config.load_run(str(path), ['run.seed=4'])) == ['run.seed']
  raw = json.loads(path.read_text())
  raw['train']['batch_sise'] = 1
  path.write_text(json.dumps(raw))
  with pytest.raises(config.ConfigError, match=f"{os.path.basename(path)}.*batch_sise"):
    config.load_run(str(path))


def test_a_run_older_than_a_key_resumes_only_with_its_value_given(tmp_path):
  # A key added after the run started: its value is what the run trained with, which the
  # error asks for (showing today's default), and an override supplies.
  cfg = config.load('baseline')
  raw = json.loads(config.to_json(cfg))
  del raw['impl']['eval_in_loop']
  path = tmp_path / 'config.json'
  path.write_text(json.dumps(raw))
  with pytest.raises(config.ConfigError, match=r"predates impl.eval_in_loop: resume with the "
                     r"value it trained with, e.g. --set impl.eval_in_loop=true"):
    config.load_run(str(path))
  assert config.load_run(str(path), ['impl.eval_in_loop=false']).impl.eval_in_loop is False
