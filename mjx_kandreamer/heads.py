"""DreamerV3's output heads on feat = concat(deter, flat stoch), each a swappable backbone
(nets.make_backbone) followed by a Linear output layer computed in float32 (a deliberate
difference: the official code computes it in the compute dtype and casts the outputs).
Init as the official heads (`embodied/jax/heads.py`, configs.yaml's outscale per head):

- reward and critic: 255 logits of a symexp two-hot distribution, output layer zero-initialised
  (so both predict exactly 0 at init);
- continue: one Bernoulli logit;
- actor: bounded normal, mean = tanh(.), std = (max - min) sigmoid(. + 2) + min, output layer
  initialised at `out_scale` of DreamerV3's init.
The output layer stays Linear for KAN backbones too: the paper swaps the MLP, and Table A1's
totals count a Linear output (configs/kan_pred.toml).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from mjx_kandreamer import dists
from mjx_kandreamer.layers import Linear
from mjx_kandreamer.nets import Spec, make_backbone


class Head(nn.Module):
  """backbone(feat) -> Linear(outputs) in float32; returns raw outputs [..., outputs]."""
  module: str                    # reward | continue | actor | critic
  kind: str
  width: int
  depth: int
  outputs: int
  out_scale: float = 1.0         # 0: zero-initialised output layer
  options: Any = None            # the kind's options (its [model.KIND] table)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feat):
    x = make_backbone(Spec(self.module, dtype=self.dtype), self.kind, self.width, self.depth,
                      self.options)(feat)
    return Linear(self.outputs, jnp.float32, self.out_scale, name='out')(x.astype(jnp.float32))


def actor_dist(raw, min_std: float, max_std: float) -> dists.BoundedNormal:
  mean_raw, std_raw = jnp.split(raw, 2, axis=-1)
  return dists.BoundedNormal(mean_raw, std_raw, min_std, max_std)


def bernoulli_nll(logit, target):
  """-[t log sigmoid(l) + (1 - t) log sigmoid(-l)] for soft targets t in [0, 1]."""
  logit = jnp.asarray(logit, jnp.float32)
  return -(target * nn.log_sigmoid(logit) + (1.0 - target) * nn.log_sigmoid(-logit))
