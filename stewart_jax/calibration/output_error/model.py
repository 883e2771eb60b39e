"""The output-error model and its solve: the prediction of what an instrument reads from the
forward kinematics of a candidate geometry, the residuals and their Jacobian (through the FK
solve, by the implicit function theorem), and the gauge-projected LM solve (`solve`)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ...campaign.frames import compose, frame_stack, session_report, vector_frame
from ...campaign.tracker import target_layout_problem
from ...model.geometry import PARAMETER_NAMES, Geometry, from_joint_parameters
from ...model.implicit import implicit_forward_kinematics
from ...model.kinematics import ANY_MODE, forward_kinematics_once
from ...numerics.cache import ONE_SHOT
from ...numerics.linalg import tall_svd
from ...numerics.lm import levenberg_marquardt, robust_weights
from ...numerics.store import stored_jit

KINDS = ("points", "poses", "distances")
RANK_RTOL = 1e-8  # relative singular value of an unobservable direction
GAUGE_ROUNDS = 2  # gauge projections after the first solve, each followed by a re-solve


# the session labels are names only: out of the static key (`drop_fields`), so campaigns
# whose sessions differ by their labels alone share one compiled program
@functools.partial(jax.tree_util.register_dataclass, data_fields=[],
                   meta_fields=["kind", "leg_columns", "targets", "estimate", "sessions"],
                   drop_fields=["session_labels"])  # fmt: skip
@dataclasses.dataclass(frozen=True)
class Model:
    """The output-error problem's layout (static: no arrays).

    Attributes:
        kind: "points", "poses" or "distances".
        leg_columns: 7 (`[b, p, Δl]` a leg) or 8 (with the reading scale `s`).
        targets: K, the targets a row (points), else 0.
        estimate: the targets (points) or the pivot and tool point (distances) are unknowns.
        sessions: the number of later sessions (poses, points): each has a frame of its
            own, 6 unknowns `[rotation vector, translation]` into the first session's frame.
        session_labels: their labels, for the parameters' names (host side only: not in
            the compiled program's key, and absent inside it).
    """

    kind: str
    leg_columns: int = 7
    targets: int = 0
    estimate: bool = False
    sessions: int = 0
    session_labels: tuple[str, ...] = ()

    @property
    def components(self) -> int:
        """Measured numbers a row."""
        return {"points": 3 * self.targets, "poses": 6, "distances": 1}[self.kind]

    @property
    def blocks(self) -> tuple[tuple[str, int], ...]:
        out = [("geometry", 6 * self.leg_columns)]
        if self.estimate and self.kind == "points":
            out.append(("targets", 3 * self.targets))
        if self.estimate and self.kind == "distances":
            out.append(("pivot_tool", 6))
        if self.sessions:
            out.append(("sessions", 6 * self.sessions))
        return tuple(out)

    def session_slice(self) -> slice:
        """The session frames' unknowns in x (empty without later sessions)."""
        n = self.parameters
        return slice(n - 6 * self.sessions, n)

    @property
    def parameters(self) -> int:
        return sum(n for _, n in self.blocks)

    def names(self) -> tuple[str, ...]:
        """A name for every unknown, in order ("leg 1 b_x", "target 1 x", "pivot x")."""
        names = [f"leg {i + 1} {k}" for i in range(6) for k in PARAMETER_NAMES[: self.leg_columns]]
        for block, _ in self.blocks[1:]:
            if block == "targets":
                names += [f"target {k + 1} {a}" for k in range(self.targets) for a in "xyz"]
            elif block == "sessions":
                labels = self.session_labels or tuple(str(k + 2) for k in range(self.sessions))
                names += [f"session {label} {q}" for label in labels
                          for q in ("rot_x", "rot_y", "rot_z", "x", "y", "z")]  # fmt: skip
            else:
                names += [f"pivot {a}" for a in "xyz"] + [f"tool {a}" for a in "xyz"]
        return tuple(names)

    def gauge(self, targets: np.ndarray | None) -> list[str]:
        """The frame symmetries no data of this kind can fix, one line each (the count of
        unobservable directions they give is in the line's leading number)."""
        lines = []
        if self.kind == "points":
            if self.estimate:
                lines.append("6: the plate frame (its origin and orientation; the targets move "
                             "with it)")  # fmt: skip
            else:
                n = _plate_gauge_known_points(targets)
                if n:
                    lines.append(f"{n}: the plate frame's rotation about the known target"
                                 + ("s' line" if n == 1 else ""))  # fmt: skip
        if self.kind == "distances":
            lines.append("3: the base frame's rotation about the pivot" if not self.estimate
                         else "6: the base frame (the pivot moves with it)")  # fmt: skip
            lines.append("3: the plate frame's rotation about the tool point" if not self.estimate
                         else "6: the plate frame (the tool point moves with it)")  # fmt: skip
        return lines


def _plate_gauge_known_points(targets) -> int:
    if targets is None or len(targets) == 0:
        return 6
    if len(targets) == 1:
        return 3
    return 1 if target_layout_problem(targets) else 0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Data:
    commands: Array  # (N, 6)
    start_rotation: Array  # (N, 3, 3) FK starts in {B}: measured poses, or the nominal's FK
    start_translation: Array  # (N, 3)
    measured: Array  # (N, m) points / distances; poses: (N, 12) [t, R row-major]
    mask: Array  # (N,) 1 for a row in the fit
    weights: Array  # (m,) per component (poses: metres per radian, or 1 / noise)
    targets: Array  # (K, 3) known (or first-guess) targets in {P}
    pivot: Array  # (3,) in {B}
    tool: Array  # (3,) in {P}
    session: Array  # (N,) int: each row's session, 0 the first (the calibration's frame)


def unpack(x: Array, model: Model, data: _Data):
    """`(geometry, targets (K, 3), pivot (3,), tool (3,))` of an unknown vector."""
    n = 6 * model.leg_columns
    geometry = from_joint_parameters(x[:n].reshape(6, model.leg_columns))
    targets, pivot, tool = data.targets, data.pivot, data.tool
    i = n
    for block, size in model.blocks[1:]:
        if block == "targets":
            targets = x[i : i + size].reshape(-1, 3)
        elif block == "pivot_tool":
            pivot, tool = x[i : i + 3], x[i + 3 : i + 6]
        i += size
    return geometry, targets, pivot, tool


def session_frames(x: Array, model: Model) -> tuple[Array, Array]:
    """`(rotations (S, 3, 3), translations (S, 3))` of every session into the first's (the
    first the identity)."""
    return frame_stack(x[model.session_slice()].reshape(-1, 6))


def fitted_sessions(x, cov, model: Model, index, labels, frames) -> dict | None:
    """The session report (`campaign.frames.session_report`) of the fitted x: each later
    session's fitted transform into the first's frame, composed with the transform its
    poses were mapped by before the fit, and its standard deviations."""
    if not model.sessions:
        return None
    v = np.asarray(x)[model.session_slice()].reshape(-1, 6)
    sd = np.sqrt(np.maximum(np.diag(cov)[model.session_slice()], 0.0)).reshape(-1, 6)
    fitted = [(np.eye(3), np.zeros(3))] + [vector_frame(w) for w in v]
    if model.kind == "poses":  # the poses were mapped by the first frames before the fit
        fitted = [compose(f, g) for f, g in zip(fitted, frames)]
    return session_report(labels, index, fitted, np.vstack([np.zeros(6), sd]))


def _measured_in_first_frame(x: Array, model: Model, data: _Data) -> Array:
    """`data.measured` with each row mapped by its session's frame (unchanged without)."""
    if not model.sessions:
        return data.measured
    rotations, translations = session_frames(x, model)
    r, t = rotations[data.session], translations[data.session]  # (N, 3, 3), (N, 3)
    n = data.measured.shape[0]
    if model.kind == "poses":
        rot = r @ data.measured[:, 3:].reshape(n, 3, 3)
        trans = jnp.einsum("nij,nj->ni", r, data.measured[:, :3]) + t
        return jnp.concatenate([trans, rot.reshape(n, 9)], 1)
    points = data.measured.reshape(n, -1, 3)
    return (jnp.einsum("nij,nkj->nki", r, points) + t[:, None]).reshape(n, -1)


def predicted_poses(geometry: Geometry, data: _Data) -> tuple[Array, Array]:
    """FK poses `(N, 3, 3)`, `(N, 3)` in {B} at the rows' readings, continued from the
    nominal's (differentiable)."""
    return jax.vmap(
        lambda c, r0, t0: implicit_forward_kinematics(geometry, c, (r0, t0), mode=ANY_MODE)
    )(data.commands, data.start_rotation, data.start_translation)


def _errors(x: Array, args) -> Array:
    """`(N, m)` predicted minus measured, unweighted (poses: metres, then radians)."""
    data, model = args
    geometry, targets, pivot, tool = unpack(x, model, data)
    r, t = predicted_poses(geometry, data)
    n = r.shape[0]
    data = dataclasses.replace(data, measured=_measured_in_first_frame(x, model, data))
    if model.kind == "points":
        points = jnp.einsum("nij,kj->nki", r, targets) + t[:, None, :]
        return points.reshape(n, -1) - data.measured
    if model.kind == "poses":
        e = r @ jnp.swapaxes(data.measured[:, 3:].reshape(n, 3, 3), -1, -2)
        rot = 0.5 * jnp.stack([e[:, 2, 1] - e[:, 1, 2], e[:, 0, 2] - e[:, 2, 0],
                               e[:, 1, 0] - e[:, 0, 1]], -1)  # fmt: skip
        return jnp.concatenate([t - data.measured[:, :3], rot], -1)
    d = jnp.linalg.norm(pivot - jnp.einsum("nij,j->ni", r, tool) - t, axis=-1)
    return (d - data.measured[:, 0])[:, None]


def output_residuals(x: Array, args) -> Array:
    """`(N m,)` weighted output errors of the rows in the fit (0 for the others): the LM
    residual. `args = (data, model)`."""
    data, _ = args
    return _in_fit(_errors(x, args) * data.weights, data).ravel()


def _in_fit(a: Array, data: _Data) -> Array:
    """`a (N, ...)` with the rows outside the fit (`data.mask`) zeroed."""
    return jnp.where(data.mask.reshape((-1,) + (1,) * (a.ndim - 1)) > 0, a, 0.0)


def _staged_residuals(x: Array, args) -> Array:
    """`output_residuals` with the unknowns outside `free` held at `start`: `args = (data,
    model, start, free)`."""
    data, model, start, free = args
    return output_residuals(jnp.where(free, x, start), (data, model))


def _staged_linearisation(x: Array, args):
    """`_staged_residuals`, its Jacobian and, as the LM's aux, the unweighted errors `(N, m)`
    and their Jacobian `(N, m, P)` at the staged point: one forward-mode pass through FK."""
    data, model, start, free = args
    errors, error_jac = errors_and_jacobian(jnp.where(free, x, start), (data, model))
    r, jac = _weighted(errors, error_jac, data)
    return r, jac * free, (errors, error_jac)


def _weighted(errors: Array, error_jac: Array, data: _Data) -> tuple[Array, Array]:
    """The LM residual `(N m,)` (`output_residuals`) and its Jacobian `(N m, P)` from the
    unweighted errors `(N, m)` and their Jacobian `(N, m, P)`."""
    r = _in_fit(errors * data.weights, data).ravel()
    jac = _in_fit(error_jac * data.weights[:, None], data).reshape(r.shape[0], -1)
    return r, jac


def _scale_mask(model: Model) -> np.ndarray:
    """`(P,)` True at the reading scales' unknowns."""
    mask = np.zeros(model.parameters, bool)
    if model.leg_columns == 8:
        mask[7 : 6 * 8 : 8] = True
    return mask


def errors_and_jacobian(x: Array, args) -> tuple[Array, Array]:
    """`(errors (N, m), d errors / dx (N, m, P))`: predicted minus measured, unweighted, and
    its Jacobian through the implicit FK (one forward-mode pass)."""
    jac, errors = jax.jacfwd(lambda v: (_errors(v, args),) * 2, has_aux=True)(x)
    return errors, jac


def _null_projector(jac, rtol):
    sv, vt = tall_svd(jnp.where(jnp.isfinite(jac), jac, 0.0))
    v = vt * (sv < rtol * sv[0])[:, None]
    return v.T @ v


_GAUGE_ROUNDS = np.int32(GAUGE_ROUNDS)  # the default, as `_dispatched_solve` passes it (int32)
# The LM's relative predicted-reduction tolerance and initial damping
# (`levenberg_marquardt`'s defaults): the fit's own. A cross-validation fold, which starts
# at the fit's optimum, passes a looser tolerance and a Gauss-Newton first step
# (`checks.fold_ftol`, `checks.FOLD_DAMPING`).
FTOL, DAMPING = 1e-18, 1e-6
_FTOL, _DAMPING = np.float64(FTOL), np.float64(DAMPING)  # as `_dispatched_solve` passes them


@functools.partial(stored_jit, static_argnames=("loss", "max_iterations"),
                   compiler_options=ONE_SHOT)  # fmt: skip
def solve(x0, x_ref, data, model, f_scale, loss="linear", max_iterations=100,
          gauge_rounds=_GAUGE_ROUNDS, ftol=_FTOL, initial_damping=_DAMPING):
    """Minimum-norm LM from `x0`, then `gauge_rounds` times (traced: one program whatever
    the count): project the unobservable part of `x - x_ref` out and re-solve (the reading
    scales free). A fit whose only use is to predict other rows (a cross-validation fold)
    needs no projection, since the gauge's directions change no prediction: 0 rounds, or
    1 with the reading scales, which only the re-solves free. With the reading scales, the
    first solve holds them at their start (the geometric problem first: from a nominal
    centimetres off, the joint scale-and-geometry solve alone can stall far from the fit).
    Returns `(x, iterations,
    converged, cost, jacobian (N m, P), residuals (N m,), errors (N, m), error Jacobian (N,
    m, P))`: the LM Jacobian and residuals with the final robust weights' roots, the errors
    unweighted. `ftol` and `initial_damping` (traced) are the LM's (`levenberg_marquardt`)."""
    args = (data, model)
    lm = functools.partial(levenberg_marquardt, _staged_residuals,
                           linearisation=_staged_linearisation, loss=loss, f_scale=f_scale,
                           max_iterations=max_iterations, solver="min-norm",
                           rank_rtol=RANK_RTOL, ftol=jnp.asarray(ftol, x0.dtype),
                           initial_damping=jnp.asarray(initial_damping, x0.dtype))  # fmt: skip
    scales = jnp.asarray(_scale_mask(model))

    def carried(errors, error_jac):  # the LM Jacobian (every column) and residuals, weighted
        r, jac = _weighted(errors, error_jac, data)
        root = jnp.sqrt(robust_weights(loss, r, f_scale))
        return root[:, None] * jac, root * r, errors, error_jac

    def round_(k, carry):  # round 0: the solve; then gauge projection and re-solve
        x, iterations, _, _, (jac, *_) = carry  # jac: at x (none yet in round 0)

        def projected():  # second order off the fit, it must still have FK solutions
            moved = x - _null_projector(jac, RANK_RTOL) @ (x - x_ref)
            return jnp.where(jnp.all(jnp.isfinite(output_residuals(moved, args))), moved, x)

        x = jax.lax.cond(k > 0, projected, lambda: x)
        s = lm(x0=x, args=(data, model, x, (k > 0) | ~scales))
        # the LM's own last evaluation: the errors and their Jacobian at s.value (the held
        # unknowns did not move, so the staged point is s.value)
        return s.value, iterations + s.iterations, s.converged, s.cost, carried(*s.aux)

    zero = jnp.zeros((), jnp.int32)
    n, m = data.measured.shape[0], model.components
    p = x0.shape[0]
    blank = (jnp.zeros((n * m, p)), jnp.zeros(n * m), jnp.zeros((n, m)), jnp.zeros((n, m, p)))
    x, iterations, converged, cost, (jac, res, errors, error_jac) = jax.lax.fori_loop(
        0, jnp.asarray(gauge_rounds, jnp.int32) + 1, round_,
        (x0, zero, jnp.asarray(False), jnp.asarray(jnp.inf), blank),
    )  # fmt: skip
    return x, iterations, converged, cost, jac, res, errors, error_jac


_errors_and_jacobian = stored_jit(errors_and_jacobian)
_fk = forward_kinematics_once
