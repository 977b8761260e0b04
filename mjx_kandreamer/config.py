"""Configuration: TOML files in configs/, inheritance, dotted overrides, validation.

`configs/baseline.toml` is the schema: every key a config may have is declared there once,
with its type (its value's: integer, float, bool, string or a list of one of them) and one
comment saying what it means and, where the values are a fixed set, which: a comment that
starts `a | b | c:` makes those the key's allowed values. Every other config names
`base = "baseline"` (or another config) and changes a few keys. Loading fails before anything
is built, with a `ConfigError` that names the offending key: unknown keys (with the closest
known one), missing keys, wrong types, values outside their allowed set, and ranges and
relations between keys (`_check_values`).

A loaded config is a tree of read-only `Config` tables: `cfg.train.batch_size`, and
`cfg.model.continue_` for the key `continue` (a Python keyword). A task's env options live in
its own table, `[env.<task module>]` (envs.options_table), and a backbone kind's options in
`[model.<kind>]` (nets.BACKBONES).

TOML is read with the standard library's `tomllib` (Python >= 3.11), so no YAML dependency.
"""

from __future__ import annotations

import difflib
import functools
import json
import keyword
import os
import re
import tomllib
import typing
from collections.abc import Mapping
from typing import Any

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'configs')
SCHEMA = 'baseline'           # the config whose file declares every key


class ConfigError(ValueError):
  """A config file, name or override is wrong; the message names the key."""


class MissingKeys(ConfigError):
  """A config lacks keys the schema declares (`keys`, dotted)."""

  def __init__(self, keys: list):
    self.keys = list(keys)
    super().__init__(f'missing config key {keys[0]}'
                     + (f' (and {len(keys) - 1} more)' if len(keys) > 1 else ''))


class Config(Mapping):
  """One table of a loaded config, read-only; keys read as attributes too (a key that is a
  Python keyword with a trailing underscore: `continue_`)."""

  def __init__(self, items: dict):
    object.__setattr__(self, '_items', dict(items))

  def __getattr__(self, name: str):
    items = object.__getattribute__(self, '_items')
    key = name[:-1] if name.endswith('_') and keyword.iskeyword(name[:-1]) else name
    if key not in items:
      raise AttributeError(f'config has no key {name!r}')
    return items[key]

  def __setattr__(self, name, value):
    raise AttributeError('a config is read-only; load it with overrides instead')

  def __getitem__(self, key):
    return self._items[key]

  def __iter__(self):
    return iter(self._items)

  def __len__(self):
    return len(self._items)

  def __eq__(self, other):
    return isinstance(other, Config) and self._items == other._items

  def __hash__(self):
    return hash(to_json(self))

  def __repr__(self):
    return f'Config({self._items!r})'


class Key(typing.NamedTuple):
  """A key of the schema: its type, its comment, its allowed values (empty: any) and its value
  in the schema's file."""
  type: Any
  comment: str
  choices: tuple
  value: Any


_CHOICES = re.compile(r'^([\w.\-]+(?: \| [\w.\-]+)+)(?::|$)')
_KEY_LINE = re.compile(r'^([A-Za-z_][\w\-]*)\s*=')
_TABLE_LINE = re.compile(r'^\[([\w.\-]+)\]')


@functools.lru_cache(maxsize=None)
def schema() -> dict[str, Key]:
  """{dotted key: Key} of every key, read from configs/baseline.toml: the type from the value,
  the comment from the key's line or, where that has none, the comment lines right above it."""
  path = os.path.join(CONFIG_DIR, f'{SCHEMA}.toml')
  with open(path, 'rb') as f:
    values = _flatten(tomllib.load(f))
  comments, table, above = {}, '', []
  with open(path) as f:
    for line in f:
      line = line.strip()
      if line.startswith('#'):
        above.append(line.lstrip('#').strip())
        continue
      if (m := _TABLE_LINE.match(line)):
        table = m.group(1) + '.'
      elif (m := _KEY_LINE.match(line)):
        trailing = line.split('#', 1)[1].strip() if '#' in line.split('=', 1)[1] else ''
        comments[table + m.group(1)] = trailing or ' '.join(above)
      above = []
  out = {}
  for key, value in values.items():
    comment = comments.get(key, '')
    m = _CHOICES.match(comment)
    out[key] = Key(_type_of(key, value), comment, tuple(m.group(1).split(' | ')) if m else (),
                   value)
  return out


def _tables(keys) -> set:
  """The dotted names of the tables that hold `keys` (env, env.walker, model.cnn, ...)."""
  return {k.rsplit('.', i)[0] for k in keys for i in range(1, k.count('.') + 1)}


def _flatten(raw: dict, prefix: str = '') -> dict:
  out = {}
  for k, v in raw.items():
    out.update(_flatten(v, f'{prefix}{k}.') if isinstance(v, dict) else {prefix + k: v})
  return out


def _type_of(key: str, value: Any):
  if isinstance(value, list):
    kinds = {type(v) for v in value}
    if len(kinds) != 1:
      raise ConfigError(f'{SCHEMA}.toml: {key} must be a non-empty list of one type')
    return tuple[kinds.pop(), ...]
  return type(value)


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


def _build(raw: dict, name: str) -> Config:
  """The checked Config tree of a raw nested dict against the schema."""
  keys = schema()
  tables = _tables(keys)
  flat = {}
  for key, value in _flatten(raw).items():
    if key in tables:
      raise ConfigError(f'{key}: expected a table, got {value!r}')
    if key not in keys:
      parts = key.split('.')
      value_above = next(('.'.join(parts[:i]) for i in range(1, len(parts))
                          if '.'.join(parts[:i]) in keys), None)
      if value_above:
        raise ConfigError(f'{value_above}: expected a value, got a table')
      raise ConfigError(f'unknown config key {key!r}{_did_you_mean(key, keys)}')
    flat[key] = _check_type(key, keys[key].type, value)
    if keys[key].choices and flat[key] not in keys[key].choices:
      raise ConfigError(f'{key}: {flat[key]!r} is not one of {", ".join(keys[key].choices)}')
  missing = [k for k in keys if k not in flat]
  if missing:
    raise MissingKeys(missing)
  tree = {'name': name}
  for key, value in flat.items():
    *path, last = key.split('.')
    node = tree
    for part in path:
      node = node.setdefault(part, {})
    node[last] = value
  return _freeze(tree)


def _did_you_mean(key: str, keys) -> str:
  """'; did you mean X?' with the closest known key in the same table, else anywhere."""
  table = key.rsplit('.', 1)[0] + '.' if '.' in key else ''
  near = [k for k in keys if k.startswith(table) and '.' not in k[len(table):]] or list(keys)
  short = {k[len(table):] if k.startswith(table) else k: k for k in near}
  close = difflib.get_close_matches(key[len(table):], short, n=1)
  return f'; did you mean {short[close[0]]!r}?' if close else ''


def _freeze(tree: dict) -> Config:
  return Config({k: _freeze(v) if isinstance(v, dict) else v for k, v in tree.items()})


def _check_values(cfg: Config):
  """Ranges and relations between keys (the module kinds are checked by nets.check_config,
  which knows the backbone table)."""
  for k in ('deter', 'hidden', 'stoch', 'classes', 'blocks'):
    if getattr(cfg.model, k) < 1:
      raise ConfigError(f'model.{k}: must be >= 1')
  if cfg.model.deter % cfg.model.blocks:
    raise ConfigError(f'model.deter ({cfg.model.deter}) must be divisible by model.blocks '
                      f'({cfg.model.blocks})')
  _check_model(cfg.model)
  if cfg.impl.decoder_subpixel and cfg.model.cnn.kernel % 2 == 0:
    raise ConfigError(f'model.cnn.kernel: must be odd with impl.decoder_subpixel = true, '
                      f'got {cfg.model.cnn.kernel}')
  if cfg.env.image_size % 2 ** len(cfg.model.cnn.mults):
    raise ConfigError(f'env.image_size ({cfg.env.image_size}) must be divisible by '
                      f'2^len(model.cnn.mults)')
  for k in ('action_repeat', 'image_size'):
    if getattr(cfg.env, k) < 1:
      raise ConfigError(f'env.{k}: must be >= 1')
  for k in ('batch_size', 'batch_length', 'num_envs', 'replay_capacity'):
    if getattr(cfg.train, k) < 1:
      raise ConfigError(f'train.{k}: must be >= 1')
  if cfg.train.replay_context < 0:
    raise ConfigError('train.replay_context: must be >= 0')
  if cfg.ac.imag_horizon < 1:
    raise ConfigError('ac.imag_horizon: must be >= 1')
  window = cfg.train.batch_length + cfg.train.replay_context
  if cfg.train.replay_capacity // cfg.train.num_envs < window:
    raise ConfigError(f'train.replay_capacity ({cfg.train.replay_capacity}) / train.num_envs '
                      f'({cfg.train.num_envs}) must hold one window of batch_length + '
                      f'replay_context = {window} steps')
  if cfg.model.obs_layers != 1:
    raise ConfigError(f'model.obs_layers: the posterior scan\'s hand-written backward '
                      f'(rssm_manual.py) computes one posterior layer, the paper\'s value; got '
                      f'{cfg.model.obs_layers}')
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


def _check_model(m: Config):
  """The model's ranges that its layers would otherwise reject only while building (the
  decoder's block map, a relation of the decoder's own, is nets.check_config's)."""
  if not 0 <= m.unimix < 1:
    raise ConfigError(f'model.unimix: must be in [0, 1), got {m.unimix}')
  if m.twohot_bins < 2:
    raise ConfigError(f'model.twohot_bins: must be >= 2, got {m.twohot_bins}')
  c = m.cnn
  if not c.mults or min(c.mults) < 1:
    raise ConfigError(f'model.cnn.mults: must be a non-empty list of integers >= 1, got {c.mults}')
  for k in ('depth', 'kernel', 'decoder_stoch_units', 'decoder_blocks'):
    if getattr(c, k) < 1:
      raise ConfigError(f'model.cnn.{k}: must be >= 1')
  for table, least in (('kan', 1), ('fastkan', 2)):
    t = m[table]
    if t.grid_size < least:
      raise ConfigError(f'model.{table}.grid_size: must be >= {least}, got {t.grid_size}')
    if len(t.grid_range) != 2 or not t.grid_range[0] < t.grid_range[1]:
      raise ConfigError(f'model.{table}.grid_range: must be [low, high] with low < high, '
                        f'got {list(t.grid_range)}')
  if m.kan.order < 0:
    raise ConfigError(f'model.kan.order: must be >= 0, got {m.kan.order}')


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
  raw.pop('code', None)                      # the run's commits (trainer), not a config key
  if not isinstance(name, str):
    raise ConfigError(f'{path}: no "name" in the run\'s config')
  try:
    return _resolve(raw, name, overrides)
  except MissingKeys as e:
    # A run older than a key: the key's value is what the run trained with, which only the
    # user can say; the schema's value is shown as a hint, never taken silently.
    given = ' '.join(f'--set {k}={json.dumps(schema()[k].value)}' for k in e.keys)
    raise ConfigError(f"{path}: the run's config predates {', '.join(e.keys)}: resume with "
                      f'the value{"s" if len(e.keys) > 1 else ""} it trained with, e.g. {given} '
                      f"({SCHEMA}.toml's today)") from None
  except ConfigError as e:
    raise ConfigError(f'{path}: {e}') from None


def _resolve(raw: dict, name: str, overrides) -> Config:
  """The checked Config of a raw nested dict (without its name) and dotted overrides."""
  for o in overrides:
    raw = apply_override(raw, o)
  cfg = _build(raw, name)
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
  return {k: to_dict(v) if isinstance(v, Config) else (list(v) if isinstance(v, tuple) else v)
          for k, v in cfg.items()}


def to_json(cfg: Config, **extra) -> str:
  """config.json's text: the config's tables, `name`, and `extra` top-level keys (a run's
  `code`, which load_run leaves out)."""
  return json.dumps({**to_dict(cfg), **extra}, indent=2, sort_keys=True)
