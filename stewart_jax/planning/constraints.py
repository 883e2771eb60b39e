"""Design constraints and feasibility (beyond the paper): leg stroke, ball-joint cone angles
at base and plate, plate tilt and FK solvability, each tightened by a margin, and checked on
the nominal and on perturbed platforms (`robust_slacks`, `feasible`, `plan_validity`)."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..model.geometry import Geometry, as_float64, perturb_geometry
from ..model.kinematics import WorkingMode, fk_jacobian, forward_kinematics, home_pose
from ..model.rotations import so3_exp
from ..numerics.cache import SEVERAL_RUNS
from ..numerics.linalg import spd_solve, symmetric_eigh_jacobi
from ..numerics.store import stored_jit

# --- constraints ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DesignConstraints:
    """What a real hexapod allows: a pytree whose limits and margins are traced (one compiled
    program serves every limit set); `robust_platforms` and whether there is a margin at
    all (`robust_m > 0`) shape the programs and are static.

    Attributes:
        stroke: `(min, max)` transducer readings, metres (default: the span of the paper's
            campaign, its fixed leg at 1 m and free legs up to 1.325 m).
        joint_angle_rad: ball-joint cone limit: the largest angle between a leg and the base
            normal at its base joint and the plate normal at its plate joint.
        max_tilt_rad: largest angle between plate and base normals.
        max_fk_condition: largest condition number of the 6x6 FK Jacobian (solvability:
            distance from singular configurations and from the workspace boundary).
        stroke_margin_m, angle_margin_rad: how far inside the stroke and angle limits every
            planned configuration stays.
        robust_m, robust_platforms: the margin M: every planned configuration must stay
            valid (inside the tightened cone and tilt limits and the FK condition limit) on
            every platform whose joints and offsets are anywhere within `± robust_m` of the
            nominal, to first order (`robust_slacks`: worst-case slack losses through the
            implicit FK derivative), and FK from the home pose must converge inside the
            limits on `robust_platforms` fixed platforms at that distance (a nonlinear
            check); `plan_validity` checks it by Monte Carlo.

    Conventions:
        - Frame: Angles against the base normal (z of {B}) at the base joints and the plate normal
          (z of {P}) at the plate joints.
        - Units: Metres (`stroke`, `stroke_margin_m`, `robust_m`), radians (angles), unitless
          (`max_fk_condition`, `robust_platforms`).
        - Shape: Scalars; `stroke (2,)` = `(min, max)`.
        - Paper: Section 3.1's procedure with ≥ 7 configurations a leg (Lemma 1); the limits are
          beyond the paper (section 3.2 expects roll-pitch angles of at most about ±15 degrees).
    """

    stroke: tuple[float, float] = (1.0, 1.325)
    joint_angle_rad: float = math.radians(80.0)
    max_tilt_rad: float = math.radians(45.0)
    max_fk_condition: float = 30.0
    stroke_margin_m: float = 0.002
    angle_margin_rad: float = math.radians(1.0)
    robust_m: float = 0.003
    robust_platforms: int = 4

    def __post_init__(self):
        # numbers as Python floats (weakly typed in a program): every limit set given as
        # numbers, numpy's included, shares one compiled program
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "stroke":
                value = tuple(float(v) for v in value)
            elif f.name == "robust_platforms":
                value = int(value)
            else:
                value = float(value)
            object.__setattr__(self, f.name, value)
        object.__setattr__(self, "_has_margin", self.robust_m > 0)
        lo, hi = self.stroke
        if not lo + 2 * self.stroke_margin_m < hi:
            raise ValueError(f"stroke: min {lo} must be below max {hi} (with margins)")
        for name in ("joint_angle_rad", "max_tilt_rad"):
            value = getattr(self, name)
            if not self.angle_margin_rad < value <= math.pi / 2:
                raise ValueError(f"{name}: {value} must be in (margin, pi/2]")
        if not self.max_fk_condition > 1:
            raise ValueError(f"max_fk_condition: {self.max_fk_condition} must exceed 1")

    @property
    def has_margin(self) -> bool:
        """`robust_m > 0` (static: it decides which checks a program runs)."""
        return self._has_margin

    @property
    def box(self) -> tuple[float, float]:
        return self.stroke[0] + self.stroke_margin_m, self.stroke[1] - self.stroke_margin_m

    def mode(self, tightened: bool = True) -> WorkingMode:
        m = self.angle_margin_rad if tightened else 0.0
        return WorkingMode(max_tilt_rad=self.max_tilt_rad - m,
                           max_joint_angle_rad=self.joint_angle_rad - m)  # fmt: skip


_TRACED_FIELDS = ("stroke", "joint_angle_rad", "max_tilt_rad", "max_fk_condition",
                  "stroke_margin_m", "angle_margin_rad", "robust_m")  # fmt: skip


def _flatten_constraints(c):
    return tuple(getattr(c, k) for k in _TRACED_FIELDS), (c.robust_platforms, c.has_margin)


def _unflatten_constraints(static, leaves):
    """A `DesignConstraints` of (maybe traced) leaves, without `__init__`'s checks."""
    c = object.__new__(DesignConstraints)
    for k, v in zip(_TRACED_FIELDS, leaves):
        object.__setattr__(c, k, v)
    object.__setattr__(c, "robust_platforms", static[0])
    object.__setattr__(c, "_has_margin", static[1])
    return c


jax.tree_util.register_pytree_node(DesignConstraints, _flatten_constraints,
                                   _unflatten_constraints)  # fmt: skip


def _angle_slacks(geometry, rotation, translation, constraints):
    """`(13,)` cosines of the joint (base, plate) and tilt angles above their tightened
    limits, each positive inside."""
    mode = constraints.mode()
    v = geometry.base - geometry.plate @ rotation.T - translation
    d = -v / jnp.linalg.norm(v, axis=-1, keepdims=True)
    z = rotation[:, 2]
    cos_joint = jnp.cos(mode.max_joint_angle_rad)
    return jnp.concatenate([d[:, 2] - cos_joint, d @ z - cos_joint,
                            (z[2] - jnp.cos(mode.max_tilt_rad))[None]])  # fmt: skip


def _condition_slack(singular_values, constraints):
    return singular_values[-1] / singular_values[0] - 1.0 / constraints.max_fk_condition


def _slacks(geometry, rotation, translation, constraints):
    """`(14,)` constraint slacks of one pose, each positive inside the tightened limits:
    cosines of the joint and tilt angles above their tightened limits, and the FK
    Jacobian's inverse condition number above its limit's inverse."""
    jac = fk_jacobian(geometry, rotation, translation)
    finite = jnp.all(jnp.isfinite(jac))  # LAPACK's SVD may not return on NaN input
    s = jnp.linalg.svd(jnp.where(finite, jac, jnp.eye(6)), compute_uv=False)
    s = jnp.where(finite, s, jnp.nan)
    return jnp.concatenate([_angle_slacks(geometry, rotation, translation, constraints),
                            _condition_slack(s, constraints)[None]])  # fmt: skip


def robust_slacks(geometry, rotation, translation, constraints):
    """`(14,)` the slacks of `_slacks` that hold, to first order, on every platform of the
    margin (`_robust_and_plain_slacks`)."""
    return _robust_and_plain_slacks(geometry, rotation, translation, constraints)[0]


def _robust_and_plain_slacks(geometry, rotation, translation, constraints):
    """`((14,) robust, (14,) plain)`: the slacks of `_slacks` that hold, to first order, on
    every platform whose joints and offsets are anywhere within `± robust_m` of `geometry`
    (the leg readings fixed, the pose moving with the platform by the implicit function
    theorem, `dpose/dθ = -(∂F/∂pose)⁻¹ ∂F/∂θ` for the leg equations F):

    - angle slacks minus their worst-case loss `robust_m Σ_θ |ds/dθ|` over the 42
      `[b_i, p_i, Δl_i]` (the tilt also with its angle grown by the worst-case plate
      rotation `robust_m Σ_θ |dω/dθ|`, since its cosine is flat at zero tilt);
    - the inverse condition number from the extreme singular values moved by their
      worst-case first-order change, `robust_m Σ_θ |u_iᵀ (dJ/dθ) v_i|` (u_i, v_i the
      singular vectors of the FK Jacobian J);

    and `_slacks` of the nominal itself (its condition slack from the same Jacobi
    singular values)."""
    # Leg i's equation, its joint angles and its FK-Jacobian row depend on its own seven
    # parameters `θ_i = [b_i, p_i, Δl_i]` and the pose only: their derivatives are taken
    # leg by leg (7 tangents a leg, not 42 over all six) and placed block-diagonally.
    theta = jnp.concatenate([geometry.base, geometry.plate, geometry.offsets[:, None]], -1)
    zero = jnp.zeros(6)

    def at(dpose):
        return so3_exp(dpose[:3]) @ rotation, translation + dpose[3:]

    def leg(th, dpose):  # (leg vector, R p_i) of one leg
        r, t = at(dpose)
        a = r @ th[3:6]
        return th[:3] - a - t, a

    def length(th, dpose):  # leg length minus offset: (1 + s) l, fixed by the readings
        return jnp.linalg.norm(leg(th, dpose)[0]) - th[6]

    def cone(th, dpose):  # the base and plate cone cosines of one leg
        v, _ = leg(th, dpose)
        d = -v / jnp.linalg.norm(v)
        return jnp.stack([d[2], d @ at(dpose)[0][:, 2]])

    def row(th, dpose):  # its row of the FK Jacobian
        v, a = leg(th, dpose)
        u = v / jnp.linalg.norm(v)
        return -jnp.concatenate([jnp.cross(a, u), u])

    def by_leg(fn):  # d fn_i / d θ_i (6, ..., 7) and d fn_i / d pose (6, ..., 6)
        return (jax.vmap(jax.jacfwd(fn, argnums=0), (0, None))(theta, zero),
                jax.vmap(jax.jacfwd(fn, argnums=1), (0, None))(theta, zero))  # fmt: skip

    def spread(local):  # (6, 7) leg i's derivatives by θ_i -> (6, 42), block-diagonal
        return (jnp.eye(6)[:, :, None] * local[:, None, :]).reshape(6, 42)

    f_theta, f_pose = by_leg(length)  # (6, 7), (6, 6)
    # No LAPACK here (a batched LAPACK call in this graph stalled on some batches): the
    # implicit-function solve by unrolled Cholesky of the normal equations, the singular
    # values and vectors by unrolled Jacobi rotations of JᵀJ.
    normal = f_pose.T @ f_pose
    # the pose's change with θ, the readings fixed (6, 42): one factorisation, 42 columns
    dpose = -spd_solve(normal, f_pose.T @ spread(f_theta))
    m = constraints.robust_m
    angles = _angle_slacks(geometry, rotation, translation, constraints)
    # d angles / d θ along the platform's FK solution (13, 42): leg i's cones (rows i and
    # 6 + i) directly through θ_i, and every angle through the pose
    cone_theta, _ = by_leg(cone)  # (6, 2, 7)
    direct = jnp.concatenate([spread(cone_theta[:, 0]), spread(cone_theta[:, 1]),
                              jnp.zeros((1, 42))])  # fmt: skip
    angles_pose = jax.jacfwd(lambda dp: _angle_slacks(geometry, *at(dp), constraints))(zero)
    d_angles = direct + angles_pose @ dpose
    jac = fk_jacobian(geometry, rotation, translation)
    eigenvalues, v = symmetric_eigh_jacobi(jax.lax.stop_gradient(jac.T @ jac))
    s = jnp.sqrt(jnp.maximum(eigenvalues[jnp.array([-1, 0])], 0.0))  # largest, smallest
    v = v[:, jnp.array([-1, 0])]
    u = (jac @ v) / jnp.where(s > 0, s, 1.0)
    # dσ = uᵀ (dJ/dθ) v (2, 42): row i of J directly through θ_i, every row through the pose
    row_theta, row_pose = by_leg(row)  # (6, 6, 7), (6, 6, 6)
    direct = (u.T[:, :, None] * jnp.einsum("ijp,jk->kip", row_theta, v)).reshape(2, 42)
    ds = direct + jnp.einsum("ik,ijq,jk->kq", u, row_pose, v) @ dpose
    delta = m * jnp.sum(jnp.abs(ds), axis=-1)
    moved = jnp.stack([s[0] + delta[0], s[1] - delta[1]])
    robust_angles = angles - m * jnp.sum(jnp.abs(d_angles), axis=-1)
    # the tilt's cosine has no first-order change at zero tilt: bound the tilt angle by the
    # worst-case plate rotation instead, tilt + M Σ_θ |dω/dθ|
    tilt = jnp.arccos(jnp.clip(rotation[2, 2], -1.0, 1.0))
    turn = m * jnp.sum(jnp.linalg.norm(dpose[:3], axis=0))
    cos_limit = jnp.cos(constraints.mode().max_tilt_rad)
    tilt_slack = jnp.cos(jnp.minimum(tilt + turn, jnp.pi)) - cos_limit
    robust_angles = robust_angles.at[12].set(jnp.minimum(robust_angles[12], tilt_slack))
    robust = jnp.concatenate([robust_angles, _condition_slack(moved, constraints)[None]])
    plain = jnp.concatenate([angles, _condition_slack(s, constraints)[None]])
    return robust, plain


def _row_feasible(geometry, commands, rotation, translation, valid, constraints):
    """`(feasible, (14,) margin loss)`: whether the row passes, and its robust slacks less
    its plain ones (zero without a margin), the first-order loss the design's steps carry
    to nearby candidates (`optimiser._candidates_ok`)."""
    lo, hi = constraints.box
    in_box = jnp.all((commands >= lo - 1e-12) & (commands <= hi + 1e-12))
    # an unreachable row's (NaN) pose is replaced by the home pose: no NaN reaches LAPACK
    home_r, home_t = home_pose(geometry, commands)
    rotation = jnp.where(valid, rotation, home_r)
    translation = jnp.where(valid, translation, home_t)
    if constraints.has_margin:  # inside the tightened limits on every platform of the margin
        slack, plain = _robust_and_plain_slacks(geometry, rotation, translation, constraints)
        loss = slack - plain
    else:
        slack = _slacks(geometry, rotation, translation, constraints)
        loss = jnp.zeros_like(slack)
    return valid & in_box & jnp.all(slack > 0), loss


def _valid_poses(fk):
    """An FK result's `(rotation, translation)` with its invalid (maybe NaN) poses replaced
    by the identity at the origin: finite input for the slacks' SVD and derivatives (the
    rows' validity is checked beside them)."""
    rotation = jnp.where(fk.valid[:, None, None], fk.rotation, jnp.eye(3))
    return rotation, jnp.where(fk.valid[:, None], fk.translation, 0.0)


def _robust_platforms(geometry, constraints):
    """The nominal and `robust_platforms` fixed perturbed copies, stacked (a batched pytree)."""
    copies = [geometry] + [
        perturb_geometry(
            jax.random.PRNGKey(i), geometry, constraints.robust_m, constraints.robust_m
        )  # fmt: skip
        for i in range(constraints.robust_platforms)
    ]
    return jax.tree.map(lambda *a: jnp.stack(a), *copies)


@jax.jit
def feasible(geometry: Geometry, commands: Array, constraints: DesignConstraints) -> Array:
    """`(n,)` whether each leg-command set `(n, 6)` satisfies every constraint under
    `geometry`: the tightened stroke box; a valid FK solution whose joint angles, tilt and
    FK condition number are inside the tightened limits; and a valid FK solution inside the
    untightened cone and tilt limits on each of the `robust_platforms` perturbed copies of
    `geometry`."""
    geometry = as_float64(geometry)
    reached, rotation, translation, valid = _reach(geometry, commands, constraints)
    return reached & _limits(geometry, commands, rotation, translation, valid, constraints)[0]


def _reach(geometry, commands, constraints):
    """`(reached (n,), rotation, translation, valid)`: `reached` where a row is in the
    tightened box with a valid FK solution on the nominal and on every robust platform
    (one FK solve over all of them); the nominal's poses and validity."""
    platforms = _robust_platforms(geometry, constraints)
    k, n = platforms.base.shape[0], commands.shape[0]
    # one flat batch of k n solves, a platform per row (a vmap over the platforms of the
    # rows' vmapped solve compiled in about twice the time)
    fk = jax.vmap(lambda g, c: forward_kinematics(g, c, mode=constraints.mode(False)))(
        jax.tree.map(lambda a: jnp.repeat(a, n, axis=0), platforms), jnp.tile(commands, (k, 1))
    )
    fk = jax.tree.map(lambda a: a.reshape((k, n) + a.shape[1:]), fk)
    lo, hi = constraints.box
    in_box = jnp.all((commands >= lo - 1e-12) & (commands <= hi + 1e-12), axis=-1)
    return in_box & jnp.all(fk.valid, axis=0), fk.rotation[0], fk.translation[0], fk.valid[0]


def _limits(geometry, commands, rotation, translation, valid, constraints):
    """`((n,), (n, 14))` the rows' (robust) joint, tilt and condition slacks inside their
    tightened limits, at the nominal's poses (`valid` False: not), and the rows' margin
    losses (`_row_feasible`)."""
    return jax.vmap(lambda c, r, t, v: _row_feasible(geometry, c, r, t, v, constraints))(
        commands, rotation, translation, valid
    )


@functools.partial(jax.jit, static_argnames=("platforms",))
def plan_validity(
    key: Array,
    nominal: Geometry,
    commands: Array,
    constraints: DesignConstraints,
    platforms: int = 1000,
) -> dict[str, Array]:
    """Monte Carlo check of a plan's margin: on `platforms` random true platforms whose
    joints and offsets are uniform within `± constraints.robust_m` of `nominal`, whether each
    planned configuration `(n, 6)` is valid: FK converges, in the working mode of the
    untightened cone and tilt limits, with the FK Jacobian's condition number within its
    limit. Checked twice: FK from the home pose, and continued from the nominal's FK pose.

    Returns `{"home": (platforms, n), "continued": (platforms, n)}` bool arrays."""
    nominal = as_float64(nominal)
    margin = constraints.robust_m
    truths = jax.vmap(lambda k: perturb_geometry(k, nominal, margin, margin))(
        jax.random.split(key, platforms)
    )
    start = forward_kinematics(nominal, commands, mode=constraints.mode(False))
    r0 = jnp.where(start.valid[:, None, None], start.rotation, jnp.eye(3))
    t0 = jnp.where(start.valid[:, None], start.translation, 0.0)
    mode = constraints.mode(False)

    def valid(g, fk):
        def condition_ok(r, t):
            jac = fk_jacobian(g, r, t)
            s = jnp.linalg.svd(jac, compute_uv=False)
            return s[0] <= constraints.max_fk_condition * s[-1]

        safe_r, safe_t = _valid_poses(fk)
        return fk.valid & jax.vmap(condition_ok)(safe_r, safe_t)

    def one(g):
        home = forward_kinematics(g, commands, mode=mode)
        continued = forward_kinematics(g, commands, (r0, t0), mode=mode)
        return valid(g, home), valid(g, continued) & start.valid

    home, continued = jax.vmap(one)(truths)
    return {"home": home, "continued": continued}


# --- random feasible plans ----------------------------------------------------------------


# rows per FK call (random plans' candidates, each chunk's exact check): one shape for
# every plan size; 512, not 4096, since a design's checks hold 100-300 rows (2 restarts of
# 108: 4096 was 95 % padding, 0.22 s a call warm) and its sampling a few thousand
FEASIBILITY_CHUNK = 512
LIMITS_CHUNK = 512  # rows per slack call: one shape (its derivatives take long to compile)


@stored_jit(compiler_options=SEVERAL_RUNS)  # tens of calls a design
def _reached_everywhere(geometry, commands, constraints):
    """`feasible`'s cheap part, `_reach` (its validity dropped: `reached` implies it)."""
    return _reach(as_float64(geometry), commands, constraints)[:3]


@stored_jit(compiler_options=SEVERAL_RUNS)  # tens of calls a design
def _within_limits(geometry, commands, rotation, translation, constraints):
    """`feasible`'s costly part, `_limits` (with the rows' margin losses), for rows that
    passed `_reached_everywhere`."""
    valid = jnp.ones(commands.shape[0], bool)
    return _limits(as_float64(geometry), commands, rotation, translation, valid, constraints)


def _padded_calls(fn, size, rows, *more):
    """`fn(rows, *more)` over `(K, ...)` arrays in calls of `size` rows (the last padded by
    repeating its first row: one compiled shape), outputs concatenated and cut to K."""
    outs = []
    for start in range(0, len(rows), size):
        parts = [np.asarray(a[start : start + size]) for a in (rows, *more)]
        k = len(parts[0])
        padded = [np.concatenate([p, np.broadcast_to(p[:1], (size - k,) + p.shape[1:])])
                  for p in parts]  # fmt: skip
        out = fn(*padded)  # numpy in: an eager `jnp.asarray` compiles a program
        outs.append(jax.tree.map(lambda a, k=k: np.asarray(a)[:k], out))
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


def _feasible_rows(nominal, rows, constraints):
    """`feasible` over any number of rows `(K, 6)`, the same answers in two passes: the
    FK on every platform for all rows, then the limits' slacks (the robust ones through
    their derivatives, most of the cost) only for the rows every platform reached."""
    return _checked_rows(nominal, rows, constraints)[0]


def _checked_rows(nominal, rows, constraints):
    """`(ok (K,), loss (K, 14))`: `_feasible_rows`'s answers, and each row's margin loss
    (`_row_feasible`; NaN for rows that some platform did not reach)."""
    rows = np.asarray(rows, np.float64)
    loss = np.full((len(rows), 14), np.nan)
    if len(rows) == 0:
        return np.zeros(0, bool), loss
    ok, rotation, translation = _padded_calls(
        lambda c: _reached_everywhere(nominal, c, constraints), FEASIBILITY_CHUNK, rows,
    )  # fmt: skip
    reached = np.flatnonzero(ok)
    if len(reached):
        within, loss[reached] = _padded_calls(
            lambda c, r, t: _within_limits(nominal, c, r, t, constraints), LIMITS_CHUNK,
            rows[reached], rotation[reached], translation[reached],
        )  # fmt: skip
        ok[reached] = within
    return ok, loss
