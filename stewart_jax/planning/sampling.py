"""Random feasible plans: the baseline a design is compared with, and the design's random
restarts (`random_plans`, `random_plan`, `verification_commands`)."""


import math

import jax
import numpy as np
from jax import Array

from ..model.geometry import Geometry, as_float64
from .constraints import DesignConstraints, _feasible_rows
from .objectives import Plan, plan_layout


def random_plans(
    key: Array,
    nominal: Geometry,
    configurations: int,
    method: str = "per-leg",
    constraints: DesignConstraints = DesignConstraints(),
    count: int = 1,
    *,
    candidates: int = 16,
    max_rounds: int = 40,
) -> np.ndarray:
    """`count` plans of uniformly random feasible configurations, `(count, n, 6)`, by
    rejection sampling: each row's free legs uniform in the tightened stroke box, each
    group's shared fixed length uniform in it too (per-leg), a row kept when `feasible`
    (the first feasible of its candidates, round by round). Deterministic for a given key.
    Raises `ValueError` when the constraints leave too little room.

    Conventions:
        - Frame: None: leg commands are readings.
        - Units: Metres.
        - Shape: `(count, n, 6)`.
        - Paper: Section 4.2's random configurations, constrained.
    """
    return _random_plans_of_keys([key], nominal, configurations, method, constraints, count,
                                 candidates, max_rounds)[0]  # fmt: skip


@jax.jit
def _two_keys(key):
    """`jax.random.split(key)` unpacked in one program (eager, the unpacking compiles its
    own)."""
    k1, k2 = jax.random.split(key)
    return k1, k2


def _random_plans_of_keys(keys, nominal, configurations, method, constraints, count=1,
                          candidates=16, max_rounds=40):  # fmt: skip
    """`random_plans` of each key in `keys`, `[(count, n, 6)]`, each the same as on its
    own: the keys' rounds run side by side, their candidates checked in one
    `_feasible_rows` call a round (a design's restarts sample their starts at once)."""
    layout = plan_layout(method, configurations)
    nominal = as_float64(nominal)
    lo, hi = constraints.box
    n = len(layout)
    onehot = layout[:, None] == np.arange(1, 7)  # (n, 6) the row's fixed leg
    states = []
    for key in keys:
        k_fixed, k_rows = _two_keys(key)
        fixed_len = _uniform(k_fixed, (count, 6), lo, hi)
        held = np.where(onehot[None], fixed_len[:, None, :], np.nan)  # (count, n, 6)
        states.append(dict(k_rows=k_rows, fixed_len=fixed_len, held=held,
                           plans=np.full((count, n, 6), np.nan),
                           have=np.zeros((count, n), bool)))  # fmt: skip
    for round_ in range(max_rounds):
        todo_of, cands = [], []
        for st in states:
            todo = np.argwhere(~st["have"])
            todo_of.append(todo)
            if len(todo) == 0:
                cands.append(np.zeros((0, candidates, 6)))
                continue
            draws = _uniform(jax.random.fold_in(st["k_rows"], round_),
                             (count, n, candidates, 6), lo, hi)  # fmt: skip
            cand = draws[todo[:, 0], todo[:, 1]]  # (k, C, 6)
            fixed = st["held"][todo[:, 0], todo[:, 1]][:, None, :]
            cands.append(np.where(np.isnan(fixed), cand, fixed))
        sizes = [len(c) for c in cands]
        if sum(sizes) == 0:
            break
        every = np.concatenate(cands)
        ok_all = _feasible_rows(nominal, every.reshape(-1, 6), constraints).reshape(
            every.shape[:2]
        )
        for st, todo, cand, ok in zip(states, todo_of, cands,
                                      np.split(ok_all, np.cumsum(sizes)[:-1])):  # fmt: skip
            hit = ok.any(axis=1)
            first = np.argmax(ok, axis=1)
            sel = todo[hit]
            st["plans"][sel[:, 0], sel[:, 1]] = cand[hit, first[hit]]
            st["have"][sel[:, 0], sel[:, 1]] = True
    for st in states:
        if not st["have"].all():
            plan, row = np.argwhere(~st["have"])[0]
            leg = layout[row]
            where = (f"leg {leg}'s group (held at {st['fixed_len'][plan, leg - 1]:.4f} m)"
                     if leg else "a free row")  # fmt: skip
            raise ValueError(
                f"no feasible configuration found for {where} in {max_rounds * candidates} "
                "random draws: widen the stroke or the joint-angle limit"
            )
    return [st["plans"] for st in states]


def _uniform(key, shape, lo, hi) -> np.ndarray:
    """`jax.random.uniform(key, shape, minval=lo, maxval=hi)`, the same numbers, drawn as
    the prefix of a flat draw whose length is a power of two: plans of every size share a
    few compiled programs (a flat draw's element i is the shaped draw's i-th in C order)."""
    size = math.prod(shape)
    flat = jax.random.uniform(key, (1 << max(size - 1, 1).bit_length(),), minval=lo, maxval=hi)
    return np.asarray(flat)[:size].reshape(shape)


def random_plan(
    key: Array,
    nominal: Geometry,
    configurations: int,
    method: str = "per-leg",
    constraints: DesignConstraints = DesignConstraints(),
) -> Plan:
    """One plan of uniformly random feasible configurations (see `random_plans`)."""
    commands = random_plans(key, nominal, configurations, method, constraints)[0]
    return Plan(commands=commands, fixed_leg=plan_layout(method, configurations))


def verification_commands(
    key: Array, nominal: Geometry, constraints: DesignConstraints, count: int = 64
) -> np.ndarray:
    """`count` random feasible leg-command sets `(count, 6)` under `nominal`: the workspace
    sample over which the `pose` objective averages the predicted error (its poses are
    their FK solutions, which `verification_sensitivity` solves for)."""
    # a joint plan of M has 6 M rows, each drawn from its own place in the key's streams:
    # the first `count` rows of the smallest plan that holds them are those of any larger
    return random_plan(key, nominal, -(-count // 6), "joint", constraints).commands[:count]
