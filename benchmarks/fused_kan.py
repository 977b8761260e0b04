"""The fused KAN / FastKAN kernels (mjx_kandreamer/fused_kan.py) against the XLA form.

python benchmarks/fused_kan.py --out bench_fused_kan.jsonl

For each kind (FastKAN's RBF branch, KAN's spline branch), row count and output width (Table
A1's predictor and actor-critic widths): the relative error of the fused forward and both
gradients against a float32 XLA reference on fresh random inputs, then forward + backward
milliseconds of (a) the MLP layer it replaces (Dense 2560 -> 256, bf16), (b) the XLA branch
(basis [N, D, J] materialised, einsum), (c) the per-basis XLA form (`impl='xla'`: J matmuls
of elementwise basis slices, recomputed in the backward), (d) the Pallas kernels per tiling. Warm, synchronised, median of
repeats; the timed part holds BENCH_LOCK when set (benchmarks/common.py).
"""

import argparse
import datetime
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.common import commit, device_name, time_fn, timing_lock, write_jsonl
from mjx_kandreamer import fused_kan, kan

KINDS = {
    # kind: (weight shape for (D, O), XLA form, fused form, widths, input scale)
    'fastkan': (lambda d, o: (d, 8, o),
                lambda x, w, dt: jnp.einsum('ndg,dgo->no', kan.rbf_basis(x, -2.0, 2.0, 8)
                                            .astype(dt), w.astype(dt)),
                lambda x, w, dt, i, t, impl='pallas': fused_kan.rbf_contract(
                    x, w, -2.0, 2.0, dt, i, t, impl),
                (30, 34), 1.5),
    'kan': (lambda d, o: (d, o, 11),
            lambda x, w, dt: jnp.einsum('nib,iob->no', kan.bspline_basis(x, -5.0, 5.0, 8, 3)
                                        .astype(dt), w.astype(dt)),
            lambda x, w, dt, i, t, impl='pallas': fused_kan.bspline_contract(
                x, w, -5.0, 5.0, 8, 3, dt, i, t, impl),
            (20, 24), 3.0),
}


def main():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--in-dim', type=int, default=2560)
  p.add_argument('--rows', type=int, nargs='+', default=[1024, 15360])
  p.add_argument('--kinds', nargs='+', default=list(KINDS), choices=list(KINDS))
  p.add_argument('--tiles', nargs='+', default=['64,64,all'], metavar='ROWS,IN,OUT',
                 help="tile sizes to compare ('all': every output in one tile)")
  p.add_argument('--repeats', type=int, default=20)
  p.add_argument('--interpret', action='store_true', help='run the kernels interpreted (CPU)')
  p.add_argument('--no-pallas', dest='pallas', action='store_false',
                 help='leave out the Pallas kernels (e.g. on a CPU, where they only interpret)')
  p.add_argument('--out', default=None)
  args = p.parse_args()
  dev, rev, bf16 = device_name(), commit(), jnp.bfloat16
  grad = lambda f: jax.jit(jax.value_and_grad(
      lambda x, w, dy: jnp.sum(f(x, w).astype(jnp.float32) * dy), (0, 1)))
  rel = lambda a, b: float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))
  for kind in args.kinds:
    shape_of, xla_form, fused_form, widths, scale = KINDS[kind]
    forms = {'xla per-basis': lambda x, w: fused_form(x, w, bf16, False, None, 'xla')}
    if args.pallas:
      forms.update({t: (lambda tiles: lambda x, w: fused_form(x, w, bf16, args.interpret, tiles))(
          tuple(None if v == 'all' else int(v) for v in t.split(','))) for t in args.tiles})
    for rows in args.rows:
      for width in widths:
        ks = jax.random.split(jax.random.PRNGKey(rows * 1000 + width), 5)
        x = scale * jax.random.normal(ks[0], (rows, args.in_dim))
        w = 0.05 * jax.random.normal(ks[1], shape_of(args.in_dim, width))
        dy = jax.random.normal(ks[2], (rows, width))
        dense_w = 0.02 * jax.random.normal(ks[3], (args.in_dim, 256))
        dense_dy = jax.random.normal(ks[4], (rows, 256))
        ref = grad(lambda x, w: xla_form(x, w, jnp.float32))(x, w, dy)
        y_ref = xla_form(x, w, jnp.float32)
        mlp = jax.jit(jax.value_and_grad(lambda x, w, dy: jnp.sum(
            (x.astype(bf16) @ w.astype(bf16)).astype(jnp.float32) * dy), (0, 1)))
        with timing_lock():
          t_mlp, _ = time_fn(mlp, x, dense_w, dense_dy, warmup=3, repeats=args.repeats)
          t_xla, _ = time_fn(grad(lambda x, w: xla_form(x, w, bf16)), x, w, dy, warmup=3,
                             repeats=args.repeats)
        for tiles, fused in forms.items():
          out = grad(fused)(x, w, dy)
          y = jax.jit(fused)(x, w).astype(jnp.float32)
          errors = dict(fwd=rel(y, y_ref), dx=rel(out[1][0], ref[1][0]),
                        dw=rel(out[1][1], ref[1][1]))
          with timing_lock():
            t_fused, _ = time_fn(grad(fused), x, w, dy, warmup=3, repeats=args.repeats)
          write_jsonl(args.out, dict(bench='fused_kan', kind=kind, rows=rows, width=width,
                                     tiles=tiles, in_dim=args.in_dim, errors=errors,
                                     mlp_ms=1e3 * t_mlp, xla_ms=1e3 * t_xla, fused_ms=1e3 * t_fused,
                                     device=dev, commit=rev,
                                     date=datetime.date.today().isoformat()))
          print(f'{kind:8s} rows {rows:6d} width {width:3d} form {tiles:13s} err fwd '
                f'{errors["fwd"]:.1e} dx {errors["dx"]:.1e} dw {errors["dw"]:.1e}  ms: mlp '
                f'{1e3 * t_mlp:.3f} xla {1e3 * t_xla:.3f} fused {1e3 * t_fused:.3f}', flush=True)

if __name__ == '__main__':
  main()
