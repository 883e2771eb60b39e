"""What output-error data cannot determine: the gauge directions (`gauge_basis`), the rank
and the undetermined combinations from the column-scaled Jacobian (QR with column pivoting,
`identifiability`)."""


import jax
import numpy as np

from ...numerics.linalg import tall_svd_np
from .model import RANK_RTOL, Model, _Data, unpack

POORLY_DETERMINED_RTOL = 1e-6


def gauge_basis(x: np.ndarray, model: Model, data: _Data) -> np.ndarray:
    """`(P, g)` the tangents in x of the frame symmetries (`Model.gauge`): infinitesimal
    rigid motions of the plate frame (fixing the known targets or tool point) and of the
    base frame (fixing a known pivot)."""
    x = np.asarray(x, np.float64)
    geometry, targets, pivot, tool = jax.tree.map(np.asarray, unpack(x, model, data))
    n = model.leg_columns
    offsets = dict(zip([b for b, _ in model.blocks],
                       np.cumsum([0] + [s for _, s in model.blocks])[:-1]))  # fmt: skip

    def motions():
        return [(np.eye(3)[a], np.zeros(3)) for a in range(3)] + [
            (np.zeros(3), np.eye(3)[a]) for a in range(3)]  # fmt: skip

    def constrained(points):  # the (ω, v) that keep `points (k, 3)` fixed: ω × q + v = 0
        if not len(points):
            return np.eye(6)
        m = np.zeros((3 * len(points), 6))
        for k, q in enumerate(points):
            for j, (w, v) in enumerate(motions()):
                m[3 * k:3 * k + 3, j] = np.cross(w, q) + v
        _, s, vt = np.linalg.svd(m)
        rank = int(np.sum(s > 1e-9 * max(s[0], 1e-300)))
        return vt[rank:].T  # (6, free)

    columns = []
    plate_known, base_known = [], []
    if model.kind == "points" and not model.estimate:
        plate_known = list(targets)
    if model.kind == "distances" and not model.estimate:
        plate_known, base_known = [tool], [pivot]
    plate_free = model.kind in ("points", "distances")
    base_free = model.kind == "distances"
    if plate_free:
        for c in constrained(np.asarray(plate_known)).T:
            w, v = c[:3], c[3:]
            t = np.zeros_like(x)
            step = np.zeros((6, n))
            step[:, 3:6] = np.cross(w, geometry.plate) + v
            t[: 6 * n] = step.ravel()
            if model.estimate and model.kind == "points":
                t[offsets["targets"]: offsets["targets"] + targets.size] = (
                    np.cross(w, targets) + v).ravel()  # fmt: skip
            if model.estimate and model.kind == "distances":
                t[offsets["pivot_tool"] + 3: offsets["pivot_tool"] + 6] = np.cross(w, tool) + v
            columns.append(t)
    if base_free:
        for c in constrained(np.asarray(base_known)).T:
            w, v = c[:3], c[3:]
            t = np.zeros_like(x)
            step = np.zeros((6, n))
            step[:, :3] = np.cross(w, geometry.base) + v
            t[: 6 * n] = step.ravel()
            if model.estimate and model.kind == "distances":
                t[offsets["pivot_tool"]: offsets["pivot_tool"] + 3] = np.cross(w, pivot) + v
            columns.append(t)
    if not columns:
        return np.zeros((len(x), 0))
    return np.stack(columns, 1)


def _gauge_count(model: Model, targets) -> int:
    return sum(int(line.split(":")[0]) for line in model.gauge(targets))


def _dominant(v, names, limit=8):
    v = np.asarray(v)
    v = v * np.sign(v[np.argmax(np.abs(v))])
    order = [i for i in np.argsort(-np.abs(v)) if abs(v[i]) >= 0.3 * np.abs(v).max()][:limit]
    return {"parameters": [names[i] for i in order],
            "coefficients": [round(float(v[i]), 4) for i in order]}  # fmt: skip


def pivoted_qr(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(|diag R| (n,), permutation (n,))` of the QR factorisation with column pivoting of
    `a (m, n)`, m >= n (Businger-Golub: at each step the remaining column of largest norm is
    eliminated next by a Householder reflection), so `|R_kk|` decreases and the first
    `rank` permuted columns are a best-conditioned independent set. Numpy; n is tens."""
    a = np.array(a, np.float64)
    m, n = a.shape
    perm = np.arange(n)
    diag = np.zeros(n)
    for k in range(min(m, n)):
        j = k + int(np.argmax(np.sum(a[k:, k:] ** 2, axis=0)))
        a[:, [k, j]], perm[[k, j]] = a[:, [j, k]], perm[[j, k]]
        x = a[k:, k]
        norm = np.linalg.norm(x)
        diag[k] = norm
        if norm == 0.0:
            continue
        v = x.copy()
        v[0] += np.copysign(norm, x[0])
        v /= np.linalg.norm(v)
        a[k:, k:] -= 2.0 * np.outer(v, v @ a[k:, k:])
    return diag, perm


def identifiability(jacobian: np.ndarray, x: np.ndarray, model: Model, data: _Data) -> dict:
    """The observable parameter combinations of an output-error Jacobian `(M, P)`:
    `{"rank", "dependent", "undetermined", "poorly_determined"}`: the numerical rank and the
    QR-pivoted dependent parameters of the column-scaled Jacobian, the unobservable
    directions beyond the frame gauge (`gauge_basis`), and the directions with a singular
    value ratio below `POORLY_DETERMINED_RTOL` (each as its dominant components)."""
    names = model.names()
    jac = np.asarray(jacobian, np.float64)
    norms = np.linalg.norm(jac, axis=0)
    scaled = jac / np.where(norms > 0, norms, 1.0)
    diag, perm = pivoted_qr(scaled)
    rank = int(np.sum(diag > RANK_RTOL * diag[0])) if diag.size else 0
    sv, vt = tall_svd_np(jac)
    ratio = sv / sv[0]
    null = vt[ratio < RANK_RTOL].T  # (P, k)
    gauge = gauge_basis(x, model, data)
    undetermined = []
    if null.shape[1]:
        if gauge.shape[1]:
            q, _ = np.linalg.qr(gauge)
            null = null - q @ (q.T @ null)
        u, s, _ = np.linalg.svd(null, full_matrices=False)
        undetermined = [_dominant(u[:, k], names) for k in np.flatnonzero(s > 0.5)]
    poor = [dict(_dominant(vt[k], names), ratio=float(ratio[k]))
            for k in np.flatnonzero((ratio >= RANK_RTOL) & (ratio < POORLY_DETERMINED_RTOL))]
    return {
        "rank": rank,
        "dependent": tuple(names[i] for i in perm[rank:]),
        "undetermined": tuple(undetermined),
        "poorly_determined": tuple(poor),
    }
