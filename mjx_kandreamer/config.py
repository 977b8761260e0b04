"""Typed configuration: TOML files in configs/, inheritance, dotted overrides, validation.

Every hyperparameter lives in a `configs/*.toml` file; the dataclasses below only say which keys
exist and their types, and hold no values. A file may name `base = "other"` to start from another
config and change a few keys. Loading fails before anything is built, with a `ConfigError` that
names the offending key: unknown keys (with the closest known one), missing keys, wrong types,
and values outside their allowed set.

TOML is read with the standard library's `tomllib` (Python >= 3.11), so no YAML dependency.
A dataclass field `continue_` is the TOML key `continue` (a Python keyword).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import os
import tomllib
import typing
from typing import Any

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'configs')


class ConfigError(ValueError):
  """A config file, name or override is wrong; the message names the key."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  task: str                    # envs.make name
  action_repeat: int
  image_size: int
  camera: str
  shadows: bool
  reflection: bool


@dataclasses.dataclass(frozen=True)
class ModuleConfig:
  kind: str                    # mlp | kan | fastkan (vector modules); cnn | kan | fastkan (image)
  width: int                   # 0 for cnn (the CNN is sized by [model.cnn])
  depth: int


@dataclasses.dataclass(frozen=True)
class CNNConfig:
  depth: int                   # channels = depth x mults
  mults: tuple[int, ...]
  kernel: int
  decoder_stoch_units: int     # the decoder's Linear on the stoch part (official: 2 x units)
  decoder_blocks: int          # groups of the decoder's block-linear map of deter


@dataclasses.dataclass(frozen=True)
class KANConfig:
  grid_size: int
  order: int
  grid_range: tuple[float, ...]
  spline_scale: str            # fixed | per_edge


@dataclasses.dataclass(frozen=True)
class FastKANConfig:
  grid_size: int
  grid_range: tuple[float, ...]
  input_norm: bool


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  deter: int
  hidden: int
  stoch: int
  classes: int
  blocks: int
  img_layers: int
  obs_layers: int
  unimix: float
  twohot_bins: int
  twohot_range: float          # bins at symexp(linspace(-range, range, bins))
  actor_min_std: float
  actor_max_std: float
  actor_out_scale: float       # init scale of the actor's output layers
  cnn: CNNConfig
  kan: KANConfig
  fastkan: FastKANConfig
  encoder: ModuleConfig
  decoder: ModuleConfig
  reward: ModuleConfig
  continue_: ModuleConfig
  actor: ModuleConfig
  critic: ModuleConfig


@dataclasses.dataclass(frozen=True)
class LossConfig:
  image: float
  reward: float
  continue_: float
  dyn: float
  rep: float
  policy: float
  value: float
  repval: float
  free_nats: float


@dataclasses.dataclass(frozen=True)
class ActorCriticConfig:
  imag_horizon: int
  discount_horizon: float      # 1 / (1 - gamma)
  return_lambda: float
  actor_entropy: float
  slow_critic_rate: float      # slow <- rate * online + (1 - rate) * slow
  slow_critic_every: int
  slow_reg: float
  retnorm_decay: float
  retnorm_limit: float
  retnorm_low: float           # percentiles
  retnorm_high: float


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  lr: float
  warmup: int
  agc: float
  agc_pmin: float
  eps: float
  beta1: float
  beta2: float


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  batch_size: int
  batch_length: int
  replay_context: int
  replay_capacity: int         # agent steps over all environments
  train_ratio: float           # replayed steps per agent step
  num_envs: int


@dataclasses.dataclass(frozen=True)
class RunConfig:
  steps: int                   # env frames (agent steps x action repeat) to train for
  seed: int
  log_every: int               # env frames between metric lines (one jitted call each)
  eval_every: int              # env frames between evaluations (0: never)
  eval_episodes: int
  video_every: int             # evaluations between eval + open-loop videos (0: never)
  openloop_context: int        # posterior steps before the open-loop prediction
  checkpoint_every: int        # env frames between checkpoints
  keep_checkpoints: int


@dataclasses.dataclass(frozen=True)
class ImplConfig:
  """How the code computes the method (configs/baseline.toml's [impl] says what each does)."""
  compute_dtype: str
  observe_impl: str
  observe_unroll: int
  imagine_unroll: int
  fuse_updates: bool
  call_iterations: int
  decoder_subpixel: bool
  render_backend: str
  physics_precision: str
  solver_iterations: int
  ls_iterations: int


@dataclasses.dataclass(frozen=True)
class Config:
  name: str
  description: str
  env: EnvConfig
  model: ModelConfig
  loss: LossConfig
  ac: ActorCriticConfig
  optim: OptimConfig
  train: TrainConfig
  run: RunConfig
  impl: ImplConfig


CHOICES = {
    'model.kan.spline_scale': ('fixed', 'per_edge'),
    'env.camera': ('side', 'back', 'corner2', 'corner', 'corner3', 'corner4', 'topview'),
    'impl.compute_dtype': ('bfloat16', 'float32'),
    'impl.observe_impl': ('manual', 'autodiff'),
    'impl.render_backend': ('auto', 'xla', 'pallas'),
    'impl.physics_precision': ('highest', 'default'),
}


def _key(field: dataclasses.Field) -> str:
  return field.name.rstrip('_')


def available() -> list[str]:
  return sorted(f[:-5] for f in os.listdir(CONFIG_DIR) if f.endswith('.toml'))


def _read(name: str, seen: tuple[str, ...] = ()) -> dict:
  path = name if name.endswith('.toml') else os.path.join(CONFIG_DIR, f'{name}.toml')
  if not os.path.isfile(path):
    raise ConfigError(f'unknown config {name!r}; known: {", ".join(available())}')
  if path in seen:
    raise ConfigError(f'config {name!r}: circular base chain {" -> ".join(seen + (path,))}')
  try:
    with open(path, 'rb') as f:
      raw = tomllib.load(f)
  except tomllib.TOMLDecodeError as e:
    raise ConfigError(f'{path}: not valid TOML: {e}') from None
  base = raw.pop('base', None)
  if base is None:
    return raw
  return _merge(_read(base, seen + (path,)), raw)


def _merge(base: dict, over: dict) -> dict:
  out = dict(base)
  for k, v in over.items():
    out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
  return out


def _parse_value(text: str) -> Any:
  try:
    return tomllib.loads(f'v = {text}')['v']
  except tomllib.TOMLDecodeError:
    return text                                 # a bare word: a string


def apply_override(raw: dict, override: str) -> dict:
  """`a.b.c=value` (value in TOML syntax; bare words are strings) into a nested dict."""
  if '=' not in override:
    raise ConfigError(f'override {override!r}: expected key=value, e.g. train.batch_size=32')
  key, text = override.split('=', 1)
  parts = key.strip().split('.')
  node = raw
  for i, part in enumerate(parts[:-1]):
    if not isinstance(node.get(part), dict):
      raise ConfigError(f'override {override!r}: {".".join(parts[:i + 1])} is not a section')
    node = node[part]
  out = _merge(raw, {})                        # copy the path we write on
  node = out
  for part in parts[:-1]:
    node[part] = dict(node[part])
    node = node[part]
  node[parts[-1]] = _parse_value(text.strip())
  return out


def _check_type(path: str, tp: Any, value: Any) -> Any:
  origin = typing.get_origin(tp)
  if origin is tuple:
    (item, _) = typing.get_args(tp)
    if not isinstance(value, (list, tuple)):
      raise ConfigError(f'{path}: expected a list of {item.__name__}, got {value!r}')
    return tuple(_check_type(f'{path}[{i}]', item, v) for i, v in enumerate(value))
  if tp is float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
      raise ConfigError(f'{path}: expected a number, got {value!r}')
    return float(value)
  if tp is int:
    if isinstance(value, bool) or not isinstance(value, int):
      raise ConfigError(f'{path}: expected an integer, got {value!r}')
    return value
  if not isinstance(value, tp):
    raise ConfigError(f'{path}: expected {tp.__name__}, got {value!r}')
  return value


def _build(cls, raw: Any, path: str):
  if not isinstance(raw, dict):
    raise ConfigError(f'{path or "config"}: expected a section, got {raw!r}')
  hints = typing.get_type_hints(cls)
  fields = {_key(f): f for f in dataclasses.fields(cls)}
  for k in raw:
    if k not in fields:
      close = difflib.get_close_matches(k, fields, n=1)
      hint = f'; did you mean {path + close[0]!r}?' if close else ''
      raise ConfigError(f'unknown config key {path + k!r}{hint}')
  kwargs = {}
  for k, f in fields.items():
    if k not in raw:
      raise ConfigError(f'missing config key {path}{k}')
    tp = hints[f.name]
    if dataclasses.is_dataclass(tp):
      kwargs[f.name] = _build(tp, raw[k], f'{path}{k}.')
    else:
      kwargs[f.name] = _check_type(f'{path}{k}', tp, raw[k])
      allowed = CHOICES.get(f'{path}{k}')
      if allowed and kwargs[f.name] not in allowed:
        raise ConfigError(f'{path}{k}: {kwargs[f.name]!r} is not one of {", ".join(allowed)}')
  return cls(**kwargs)


def _check_values(cfg: Config):
  """Ranges and relations between keys (the module kinds are checked by agent.check_config,
  which knows the backbone table)."""
  for k in ('deter', 'hidden', 'stoch', 'classes', 'blocks'):
    if getattr(cfg.model, k) < 1:
      raise ConfigError(f'model.{k}: must be >= 1')
  if cfg.model.deter % cfg.model.blocks:
    raise ConfigError(f'model.deter ({cfg.model.deter}) must be divisible by model.blocks '
                      f'({cfg.model.blocks})')
  if cfg.impl.decoder_subpixel and cfg.model.cnn.kernel % 2 == 0:
    raise ConfigError(f'model.cnn.kernel: must be odd with impl.decoder_subpixel = true, '
                      f'got {cfg.model.cnn.kernel}')
  if cfg.env.image_size % 2 ** len(cfg.model.cnn.mults):
    raise ConfigError(f'env.image_size ({cfg.env.image_size}) must be divisible by '
                      f'2^len(model.cnn.mults)')
  for k in ('batch_size', 'batch_length', 'num_envs', 'replay_capacity'):
    if getattr(cfg.train, k) < 1:
      raise ConfigError(f'train.{k}: must be >= 1')
  window = cfg.train.batch_length + cfg.train.replay_context
  if cfg.train.replay_capacity // cfg.train.num_envs < window:
    raise ConfigError(f'train.replay_capacity ({cfg.train.replay_capacity}) / train.num_envs '
                      f'({cfg.train.num_envs}) must hold one window of batch_length + '
                      f'replay_context = {window} steps')
  if cfg.impl.observe_impl == 'manual' and cfg.model.obs_layers != 1:
    raise ConfigError(f'impl.observe_impl "manual" computes one posterior layer; '
                      f'model.obs_layers is {cfg.model.obs_layers} (use "autodiff")')
  for k in ('observe_unroll', 'imagine_unroll', 'call_iterations', 'solver_iterations',
            'ls_iterations'):
    if getattr(cfg.impl, k) < 1:
      raise ConfigError(f'impl.{k}: must be >= 1')
  for k in ('steps', 'log_every', 'checkpoint_every', 'keep_checkpoints', 'eval_episodes'):
    if getattr(cfg.run, k) < 1:
      raise ConfigError(f'run.{k}: must be >= 1')
  for k in ('eval_every', 'video_every'):
    if getattr(cfg.run, k) < 0:
      raise ConfigError(f'run.{k}: must be >= 0')
  if cfg.run.video_every and not 0 < cfg.run.openloop_context < cfg.train.batch_length:
    raise ConfigError(f'run.openloop_context ({cfg.run.openloop_context}) must be in '
                      f'1..train.batch_length - 1 ({cfg.train.batch_length - 1})')


def load(name: str, overrides: typing.Sequence[str] = ()) -> Config:
  """The config `name` (configs/NAME.toml or a path) with dotted `overrides` applied."""
  raw = _read(name)
  if 'name' in raw:
    raise ConfigError(f'config {name!r}: "name" is not a key (it is the file name)')
  return _resolve(raw, os.path.basename(name)[:-5] if name.endswith('.toml') else name,
                  overrides)


def load_run(path: str, overrides: typing.Sequence[str] = ()) -> Config:
  """The config a run wrote to its logdir (config.json), with dotted `overrides` applied."""
  try:
    with open(path) as f:
      raw = json.load(f)
  except (OSError, ValueError) as e:
    raise ConfigError(f'{path}: cannot read the run\'s config: {e}') from None
  name = raw.pop('name', None)
  if not isinstance(name, str):
    raise ConfigError(f'{path}: no "name" in the run\'s config')
  try:
    return _resolve(raw, name, overrides)
  except ConfigError as e:
    raise ConfigError(f'{path}: {e}') from None


def _resolve(raw: dict, name: str, overrides) -> Config:
  """The checked Config of a raw nested dict (without its name) and dotted overrides."""
  for o in overrides:
    raw = apply_override(raw, o)
  cfg = _build(Config, dict(raw, name=name), '')
  _check_values(cfg)
  return cfg


def differences(a: Config, b: Config) -> list[str]:
  """The dotted keys whose values differ between two configs (the description aside)."""
  def flat(d, prefix=''):
    out = {}
    for k, v in d.items():
      out.update(flat(v, f'{prefix}{k}.') if isinstance(v, dict) else {prefix + k: v})
    return out
  fa, fb = flat(to_dict(a)), flat(to_dict(b))
  return sorted(k for k in set(fa) | set(fb) if k != 'description' and fa.get(k) != fb.get(k))


def to_dict(cfg: Config) -> dict:
  """Nested plain dict with TOML key names (for config.json in the logdir)."""
  out = {}
  for f in dataclasses.fields(cfg):
    v = getattr(cfg, f.name)
    out[_key(f)] = to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
  return out


def to_json(cfg: Config) -> str:
  return json.dumps(to_dict(cfg), indent=2, sort_keys=True)
