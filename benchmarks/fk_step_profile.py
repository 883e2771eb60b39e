"""What one FK Newton step costs, and why (issue 48's profile of the step).

    python -m benchmarks.fk_step_profile

Compiles the scalar-form Newton step (`_newton_update` after `_scalar_residual_jacobian`)
and its three parts, each vmapped over N = 1000 solves, and prints XLA's own cost analysis
(flops, transcendentals, bytes accessed, per solve), the number of fusions in the compiled
program and the best of 30 wall times per solve. A variant of the step on squared leg
lengths (no square root or division per leg) is compiled beside it: fewer operations
written, more executed.
"""

import re
import time

import jax
import jax.numpy as jnp
import numpy as np

import stewart_jax as sj
from stewart_jax.model import kinematics as K
from stewart_jax.numerics.linalg import cholesky_solve_unrolled

N = 1000


def _measure(name, fn, n_args):
    args = [jnp.asarray(np.random.default_rng(i).normal(size=N)) for i in range(n_args)]
    args[0] = args[0] + 4.0  # a quaternion near the identity
    compiled = jax.jit(jax.vmap(fn)).lower(*args).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    fusions = len(re.findall(r"fusion[.0-9]* = ", compiled.as_text()))
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(30):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    row = {"part": name, "flops": cost["flops"] / N,
           "transcendentals": cost.get("transcendentals", 0.0) / N,
           "bytes": cost["bytes accessed"] / N, "fusions": fusions,
           "ns": min(times) / N * 1e9}  # fmt: skip
    print("{part:28s} {flops:6.0f} flops {transcendentals:4.0f} transc {bytes:6.0f} B "
          "{fusions:4d} fusions {ns:6.0f} ns".format(**row), flush=True)  # fmt: skip
    return row


def _squared_step(base, plate, actual, q, t):
    """The step on `f_i = (||v_i||² - L_i²) / 2`, Jacobian rows `-[R p_i × v_i, v_i]`."""
    rot = K._quaternion_matrix(q)
    r, jac = [], []
    for i in range(6):
        a = [sum(rot[k][c] * plate[i][c] for c in range(3)) for k in range(3)]
        v = [base[i][k] - a[k] - t[k] for k in range(3)]
        r.append(0.5 * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] - actual[i] * actual[i]))
        cross = [a[1] * v[2] - a[2] * v[1], a[2] * v[0] - a[0] * v[2], a[0] * v[1] - a[1] * v[0]]
        jac.append([-c for c in cross] + [-vk for vk in v])
    a = {(i, j): sum(row[i] * row[j] for row in jac) for i in range(6) for j in range(i + 1)}
    g = [-sum(row[i] * ri for row, ri in zip(jac, r)) for i in range(6)]
    return tuple(cholesky_solve_unrolled(a, g))


def main():
    base, plate = K._scalars(sj.zhuang_roth_1993())

    def residual_jacobian(*x):
        r, jac = K._scalar_residual_jacobian(base, plate, jnp.stack(x[7:13]), x[0:4], x[4:7])
        return (r, *jac)

    def normal_equations(*x):
        r, jac = x[:6], [x[6 + 6 * k : 12 + 6 * k] for k in range(6)]
        a = {(i, j): sum(row[i] * row[j] for row in jac) for i in range(6) for j in range(i + 1)}
        return tuple(a.values()) + tuple(-sum(row[i] * ri for row, ri in zip(jac, r))
                                         for i in range(6))  # fmt: skip

    def cholesky(*x):
        pairs = [(i, j) for i in range(6) for j in range(i + 1)]
        a = {ij: x[k] + (8.0 if ij[0] == ij[1] else 0.0) for k, ij in enumerate(pairs)}
        return tuple(cholesky_solve_unrolled(a, list(x[21:27])))

    def step(*x):
        r, jac = K._scalar_residual_jacobian(base, plate, jnp.stack(x[7:13]), x[0:4], x[4:7])
        no = jnp.asarray(False)
        q, t, _ = K._newton_update(x[0:4], x[4:7], r, jac, no, no)
        return q + t

    # the squared variant on one scalar a leg and coordinate: `[leg][coordinate]`
    base_legs = [[base[k][i] for k in range(3)] for i in range(6)]
    plate_legs = [[plate[k][i] for k in range(3)] for i in range(6)]

    rows = [
        _measure("residual and Jacobian", residual_jacobian, 13),
        _measure("normal equations", normal_equations, 42),
        _measure("Cholesky solve", cholesky, 27),
        _measure("the whole step", step, 13),
        _measure("squared-length step variant", lambda *x: _squared_step(
            base_legs, plate_legs, list(x[7:13]), x[0:4], x[4:7]), 13),
    ]  # fmt: skip
    return rows


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    main()
