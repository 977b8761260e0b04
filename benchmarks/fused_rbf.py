"""The fused FastKAN RBF kernels (mjx_kandreamer/fused_rbf.py) against the XLA form.

python benchmarks/fused_rbf.py --out bench_fused_rbf.jsonl

For each row count and output width: the relative error of the fused forward and both
gradients against a float32 XLA reference on fresh random inputs, then forward + backward
milliseconds of (a) the MLP layer it replaces (Dense 2560 -> 256, bf16), (b) the XLA RBF
branch (basis [N, D, G] materialised, einsum), (c) the fused kernels. Warm, synchronised,
median of repeats; the timed part holds BENCH_LOCK when set (benchmarks/common.py).
"""

import argparse
import datetime
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.common import commit, device_name, time_fn, timing_lock, write_jsonl
from mjx_kandreamer import fused_rbf, kan

LO, HI, G = -2.0, 2.0, 8


def xla_rbf(x, w, dtype):
  basis = kan.rbf_basis(x, LO, HI, G).astype(dtype)
  return jnp.einsum('ndg,dgo->no', basis, w.astype(dtype))


def main():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--in-dim', type=int, default=2560)
  p.add_argument('--rows', type=int, nargs='+', default=[1024, 15360])
  p.add_argument('--widths', type=int, nargs='+', default=[30, 34])
  p.add_argument('--repeats', type=int, default=20)
  p.add_argument('--interpret', action='store_true', help='run the kernels interpreted (CPU)')
  p.add_argument('--out', default=None)
  args = p.parse_args()
  dev, rev, bf16 = device_name(), commit(), jnp.bfloat16
  fused = lambda x, w: fused_rbf.rbf_contract(x, w, LO, HI, bf16, interpret=args.interpret)
  grad = lambda f: jax.jit(jax.value_and_grad(
      lambda x, w, dy: jnp.sum(f(x, w).astype(jnp.float32) * dy), (0, 1)))
  rows_out = []
  for rows in args.rows:
    for width in args.widths:
      ks = jax.random.split(jax.random.PRNGKey(rows * 1000 + width), 5)
      x = 1.5 * jax.random.normal(ks[0], (rows, args.in_dim))
      w = 0.05 * jax.random.normal(ks[1], (args.in_dim, G, width))
      dy = jax.random.normal(ks[2], (rows, width))
      dense_w = 0.02 * jax.random.normal(ks[3], (args.in_dim, 256))
      dense_dy = jax.random.normal(ks[4], (rows, 256))
      ref = grad(lambda x, w: xla_rbf(x, w, jnp.float32))(x, w, dy)
      out = grad(fused)(x, w, dy)
      y_ref, y = xla_rbf(x, w, jnp.float32), jax.jit(fused)(x, w).astype(jnp.float32)
      rel = lambda a, b: float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))
      errors = dict(fwd=rel(y, y_ref), dx=rel(out[1][0], ref[1][0]), dw=rel(out[1][1], ref[1][1]))
      mlp = jax.jit(jax.value_and_grad(lambda x, w, dy: jnp.sum(
          (x.astype(bf16) @ w.astype(bf16)).astype(jnp.float32) * dy), (0, 1)))
      with timing_lock():
        t_mlp, _ = time_fn(mlp, x, dense_w, dense_dy, warmup=3, repeats=args.repeats)
        t_xla, _ = time_fn(grad(lambda x, w: xla_rbf(x, w, bf16)), x, w, dy, warmup=3,
                           repeats=args.repeats)
        t_fused, _ = time_fn(grad(fused), x, w, dy, warmup=3, repeats=args.repeats)
      rec = dict(bench='fused_rbf', rows=rows, width=width, in_dim=args.in_dim, errors=errors,
                 mlp_ms=1e3 * t_mlp, xla_rbf_ms=1e3 * t_xla, fused_rbf_ms=1e3 * t_fused,
                 device=dev, commit=rev, date=datetime.date.today().isoformat())
      write_jsonl(args.out, rec)
      rows_out.append(rec)
      print(f'rows {rows:6d} width {width:3d}  err fwd {errors["fwd"]:.1e} dx {errors["dx"]:.1e} '
            f'dw {errors["dw"]:.1e}  ms: mlp {1e3 * t_mlp:.3f} xla-rbf {1e3 * t_xla:.3f} '
            f'fused {1e3 * t_fused:.3f}', flush=True)


if __name__ == '__main__':
  main()
