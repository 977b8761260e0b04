"""What a run's KAN layers learn: the edge functions phi_oi of the first KAN or FastKAN layer of
the reward and continue predictors and of the actor, at every evaluation.

Each probed layer's edges are chosen at the run's first evaluation by the variance of their
outputs phi_oi(x_i) over ROWS replayed latents (feat = concat(deter, flat stoch), the heads'
input): the EDGES that vary most, then the DETER_EDGES that vary most of the others leaving a
deterministic input. The stochastic inputs are one-hot, so an edge leaving one is only ever
evaluated at 0 and 1; the deterministic inputs take a continuum of values, where the shape of
phi is used. The edges are kept for the run, so successive lines show the same functions
change. A KAN edge's phi(x) = w_b silu(x) + w_s spline(x) is sampled at POINTS inputs on the
layer's grid range; a FastKAN edge's RBF branch (its learned univariate function; the base
branch is a linear map of silu(x_i)) at POINTS normalised inputs on the centres' range. The
trainer writes one JSON line per evaluation to FILE in the logdir:

  {"env_frames": F, "layers": {"reward/0": {"x": [POINTS], "edges": [[i, o] x SHOWN],
   "phi": [[POINTS] x SHOWN], "output_var": [SHOWN]}, ...}}    (SHOWN = EDGES + DETER_EDGES)

`output_var` is each edge's output variance over the replayed latents at that evaluation.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp

from mjx_kandreamer import kan, nets, runs
from mjx_kandreamer import replay as replay_lib
from mjx_kandreamer.agent import features
from mjx_kandreamer.rssm import RSSMState

EDGES, DETER_EDGES, POINTS, ROWS = 6, 6, 33, 512
SHOWN = EDGES + DETER_EDGES      # edges per probed layer
FILE = runs.KAN_FUNCTIONS     # the file report.py reads


def probed(cfg) -> tuple[str, ...]:
  """The modules of runs.PROBED that the config makes KAN or FastKAN stacks."""
  return tuple(m for m in runs.PROBED if cfg.model[m].kind in runs.KAN_KINDS)


def _curves(kind: str, params, options: dict):
  """(x [POINTS], phi of every edge on x [POINTS, D, O]) of one layer."""
  default = kan.KAN_RANGE if kind == 'kan' else kan.FASTKAN_RANGE
  x = jnp.linspace(*options.get('grid_range', default), POINTS)
  if kind == 'fastkan':
    return x, kan.fastkan_rbf_curves(params, x, **options)
  d_in = params['base_weight'].shape[0]
  return x, kan.kan_edge_outputs(params, jnp.broadcast_to(x[:, None], (POINTS, d_in)), **options)


def top_edges(var, deter: int):
  """int32 [SHOWN, 2] (input, output) edges of a layer whose edge outputs have variance `var`
  [D, O]: the EDGES largest, in decreasing order, then the DETER_EDGES largest of the other
  edges from the first `deter` inputs (the deterministic state)."""
  flat = var.reshape(-1)
  _, first = jax.lax.top_k(flat, EDGES)
  # Inputs are rows: the deterministic inputs' edges are the first deter * O flat entries.
  _, second = jax.lax.top_k(flat.at[first].set(-jnp.inf)[:deter * var.shape[1]], DETER_EDGES)
  both = jnp.concatenate([first, second])
  return jnp.stack(jnp.divmod(both, var.shape[1]), -1).astype(jnp.int32)


def make_probe(cfg):
  """(params, replay, key, edges {module: int32 [SHOWN, 2]}) -> {module: {x, phi [SHOWN,
  POINTS], output_var [SHOWN] at `edges`; top_edges, top_phi, top_var at the edges top_edges
  chooses now}}; jit it."""
  modules = probed(cfg)
  classes = cfg.model.classes

  def probe(params, replay, key, edges):
    env, idx = replay_lib.sample_indices(replay, key, ROWS, 1)
    batch = replay_lib.gather(replay, env, idx, classes)
    feat = features(RSSMState(batch['deter'][:, 0], batch['stoch'][:, 0]))
    out = {}
    for module in modules:
      kind = cfg.model[module].kind
      options = nets.options(cfg, kind)
      layer = params[module][module][f'{kind}0']
      outputs = (kan.kan_edge_outputs if kind == 'kan' else kan.fastkan_edge_outputs)
      var = outputs(layer, feat, **options).var(0)                       # [D, O]
      x, phi = _curves(kind, layer, options)
      top = top_edges(var, batch['deter'].shape[-1])
      at = lambda e: (phi[:, e[:, 0], e[:, 1]].T, var[e[:, 0], e[:, 1]])
      (p, v), (tp, tv) = at(edges[module]), at(top)
      out[module] = dict(x=x, phi=p, output_var=v, top_edges=top, top_phi=tp, top_var=tv)
    return out

  return probe


def no_edges(cfg) -> dict:
  """The `edges` argument before any are chosen (the first evaluation takes its top ones)."""
  return {m: jnp.zeros((SHOWN, 2), jnp.int32) for m in probed(cfg)}


def write_line(logdir: str, frames: int, out: dict, chosen: dict | None) -> dict:
  """Appends one evaluation's line to FILE (one seed's `out`, host values) and returns the
  edges it shows: `chosen` ({module: [[i, o], ...]}, the edges `out` was probed at), or where
  None (the first evaluation) this evaluation's top edges, which the run then keeps."""
  first = chosen is None
  chosen = {m: o['top_edges'].tolist() for m, o in out.items()} if first else chosen
  layers = {}
  for module, o in out.items():
    phi, var = (o['top_phi'], o['top_var']) if first else (o['phi'], o['output_var'])
    layers[f'{module}/0'] = {'x': _rounded(o['x']), 'edges': chosen[module],
                             'phi': [_rounded(row) for row in phi],
                             'output_var': _rounded(var)}
  with open(os.path.join(logdir, FILE), 'a') as f:
    f.write(json.dumps({'env_frames': frames, 'layers': layers}) + '\n')
  return chosen


def _rounded(values) -> list:
  return [float(f'{float(v):.5g}') for v in values]
