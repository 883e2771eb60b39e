"""Batching helpers: single-instance kinematic functions over leading batch dimensions, and
row counts rounded up to a few compiled sizes."""

import jax
import jax.numpy as jnp
import numpy as np


def padded_size(n: int) -> int:
    """The row count a program is compiled for: `n` rounded up to one of four sizes per
    octave (8, 10, 12, 14, 16, 20, ..., 96, 112, 128, 160, ...; at most 25 % padding, mask
    0). Campaigns of nearby sizes share one compiled computation, in memory and in the
    persistent compilation cache."""
    if n <= 8:
        return 8
    step = 2 ** (int(np.log2(n)) - 2)
    return -(-n // step) * step


def pad_rows(tree, n: int):
    """Every array leaf of `tree` (rows first, all with the same row count) padded to `n`
    rows by repeating its last row: the padding rows are copies of a real one (a solve on
    them converges as that row does), for the caller to mask or slice off."""

    def pad(a):
        a = np.asarray(a)
        return np.concatenate([a, np.repeat(a[-1:], n - len(a), axis=0)]) if n > len(a) else a

    return jax.tree.map(pad, tree)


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
