"""Matrix products with operands in the compute dtype, accumulated and returned in float32.

On a GPU this is a bf16 x bf16 -> f32 product (`preferred_element_type`). XLA:CPU runs that
form inside loops but not as a top-level library call ("Unsupported element type for
DotThunk::Execute: BF16 x BF16 = F32", e.g. once a scan is unrolled whole). So on the CPU the
operands, rounded to the compute dtype, are widened to float32 first: the products of two
bf16 values are exact in float32, so the result is the same sum.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def einsum(spec: str, a, b, dtype):
  """jnp.einsum(spec, a, b) with a and b rounded to `dtype`, accumulated in float32."""
  a, b = a.astype(dtype), b.astype(dtype)
  if dtype == jnp.float32:
    return jnp.einsum(spec, a, b)
  widened = lambda: jnp.einsum(spec, a.astype(jnp.float32), b.astype(jnp.float32))
  mixed = lambda: jnp.einsum(spec, a, b, preferred_element_type=jnp.float32)
  return jax.lax.platform_dependent(cpu=widened, default=mixed)


def matmul(a, b, dtype):
  """a @ b (2-D b, any leading axes of a), as `einsum`."""
  return einsum('...i,io->...o', a, b, dtype)
