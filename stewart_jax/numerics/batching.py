"""Batching helper: single-instance kinematic functions over leading batch dimensions."""

import jax
import jax.numpy as jnp


def vmap_leading(fn, core_dims: tuple[int, ...]):
    """Batch `fn(geometry, *arrays)` over the arrays' leading dimensions.

    `core_dims[k]` is the number of trailing (per-instance) dimensions of array k, e.g. 2 for
    a rotation `(3, 3)`. The arrays' leading shapes are broadcast together; `geometry` (and
    anything closed over) is shared. Each leading dimension becomes one `jax.vmap`.
    """

    def batched(geometry, *arrays):
        arrays = [jnp.asarray(a, dtype=jnp.float64) for a in arrays]
        batch = jnp.broadcast_shapes(*(a.shape[: a.ndim - c] for a, c in zip(arrays, core_dims)))
        arrays = [
            jnp.broadcast_to(a, batch + a.shape[a.ndim - c :]) for a, c in zip(arrays, core_dims)
        ]
        f = fn
        for _ in batch:
            f = jax.vmap(f, in_axes=(None,) + (0,) * len(arrays))
        return f(geometry, *arrays)

    return batched
