"""Random feasible plans: the baseline a design is compared with, and the design's random
restarts (`random_plans`, `random_plan`, `verification_poses`)."""


import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..model.geometry import Geometry, as_float64
from ..model.kinematics import forward_kinematics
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
    layout = plan_layout(method, configurations)
    nominal = as_float64(nominal)
    lo, hi = constraints.box
    n = len(layout)
    k_fixed, k_rows = jax.random.split(key)
    fixed_len = _uniform(k_fixed, (count, 6), lo, hi)
    onehot = layout[:, None] == np.arange(1, 7)  # (n, 6) the row's fixed leg
    held = np.where(onehot[None], fixed_len[:, None, :], np.nan)  # (count, n, 6)
    plans = np.full((count, n, 6), np.nan)
    have = np.zeros((count, n), bool)
    for round_ in range(max_rounds):
        if have.all():
            break
        todo = np.argwhere(~have)
        draws = _uniform(jax.random.fold_in(k_rows, round_), (count, n, candidates, 6), lo, hi)
        cand = draws[todo[:, 0], todo[:, 1]]  # (k, C, 6)
        fixed = held[todo[:, 0], todo[:, 1]][:, None, :]
        cand = np.where(np.isnan(fixed), cand, fixed)
        ok = _feasible_rows(nominal, cand.reshape(-1, 6), constraints).reshape(cand.shape[:2])
        hit = ok.any(axis=1)
        first = np.argmax(ok, axis=1)
        sel = todo[hit]
        plans[sel[:, 0], sel[:, 1]] = cand[hit, first[hit]]
        have[sel[:, 0], sel[:, 1]] = True
    if not have.all():
        plan, row = np.argwhere(~have)[0]
        leg = layout[row]
        where = (
            f"leg {leg}'s group (held at {fixed_len[plan, leg - 1]:.4f} m)" if leg else "a free row"
        )
        raise ValueError(
            f"no feasible configuration found for {where} in {max_rounds * candidates} "
            "random draws: widen the stroke or the joint-angle limit"
        )
    return plans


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


def verification_poses(
    key: Array, nominal: Geometry, constraints: DesignConstraints, count: int = 64
) -> tuple[Array, Array]:
    """`count` random feasible poses (rotation, translation) under `nominal`: the workspace
    sample over which the `pose` objective averages the predicted error."""
    plan = random_plan(key, nominal, count, "joint", constraints)
    fk = forward_kinematics(as_float64(nominal), jnp.asarray(plan.commands[:count]))
    return fk.rotation, fk.translation
