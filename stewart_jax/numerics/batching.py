"""Batching helpers: single-instance kinematic functions over leading batch dimensions, and
row counts rounded up to a few compiled sizes."""

import functools
import inspect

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


def in_trace(tree) -> bool:
    """Whether a call with arguments `tree` is inside another program's trace (a leaf is a
    tracer: jit, vmap, grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))


class RowBucketed:
    """A top-level program whose row arguments (named in `rows`, the rows their leading
    axis, `core` their per-row dimensions) are padded to `padded_size` with copies of the
    last row and whose every output leaf is sliced back to the rows (numpy): campaigns and
    pose lists of nearby sizes share one compiled program. Inside a transformation
    (tracers), with more than one leading axis or with no rows, it is the program itself.
    Other attributes are the program's (`jitted`, `lower`, ...)."""

    def __init__(self, program, rows: dict[str, int]):
        self.program, self.rows = program, dict(rows)
        self._signature = inspect.signature(program)
        functools.update_wrapper(self, program)

    def __getattr__(self, attr):
        return getattr(self.program, attr)

    def __call__(self, *args, **kwargs):
        bound = self._signature.bind(*args, **kwargs)
        given = {k: bound.arguments[k] for k in self.rows if k in bound.arguments}
        if not given or in_trace(given):
            return self.program(*args, **kwargs)
        leading = {np.ndim(v) - self.rows[k] for k, v in given.items()}
        lengths = {np.shape(v)[0] for v in given.values() if np.ndim(v)}
        if leading != {1} or len(lengths) != 1 or not min(lengths):
            return self.program(*args, **kwargs)
        n = lengths.pop()
        for k, v in given.items():
            bound.arguments[k] = pad_rows(np.asarray(v), padded_size(n))
        out = self.program(*bound.args, **bound.kwargs)
        return jax.tree.map(lambda a: np.asarray(a)[:n], out)


def row_bucketed(**rows: int):
    """Decorator: `RowBucketed(program, rows)`, e.g. `@row_bucketed(commands=1)` over a
    `stored_jit` program whose `commands` are `(n, 6)`."""
    return lambda program: RowBucketed(program, rows)
