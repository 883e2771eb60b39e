"""The order of the rows: a step (an instrument that moved, a remounted marker set, a bumped
target) or a drift, tested after every fit.

A campaign's rows come in the order they were measured. From the row where a tracker was
knocked on, every row is measured in a frame of its own, so the fit's residuals carry a step.
The test works on the fit's linearisation, in whitened units (each residual divided by its
noise: stated, or the rows' own RMS per component):

- `r (n m,)` the residuals of the rows in the fit, `J (n m, P)` their Jacobian in the fit's
  unknowns (projected out first: `r` is orthogonal to `J`'s range at a least-squares fit);
- per step model, `G (n, m, q)`: each row's residual Jacobian in the model's parameters `θ`
  (a station move: the rigid map of the later rows' measurements, 6; a marker set or tool
  moved on the plate: 6; one target moved in {P}: 3), so that the rows from `s` on follow
  `r + G θ`.

For every candidate first row `s` of a later session (trimmed: at least `TRIM_FRACTION` of
the rows, and enough to fix `q` parameters, on each side), the step's share of the residual
sum of squares follows from cumulative sums over the rows (the score, `Σ_{j >= s} G_jᵀ r_j`,
and the information projected off the geometry, `Σ G_jᵀ G_j - CᵀC`), with no refit:
`ΔRSS_s = g_sᵀ A_s⁺ g_s`. The statistic is the scale-free F form,
`F_s = (ΔRSS_s / q) / ((RSS - ΔRSS_s) / (dof - q))`, so a misstated noise figure creates no
step. Its significance is corrected for every position and model scanned by a parametric
bootstrap of the same scan: Gaussian residuals projected off `J` (the null of no step, for
this design), each scanned in full; `p = (1 + #{sup F* >= sup F}) / (1 + draws)`. The
draws are sequential: `FIRST_DRAWS` first, all `DRAWS` only where those leave `p <=
EARLY_P` (a clean fit pays for 199 scans, a suspect one for 1999).

A significant step is reported as a suspected session only when it matters: it lowers the
cross-validated error (folds as the fit's, each fold refitted on the linearisation) by at
least `MATTERS_CV`, or, where the noise is stated, the move is at least `MATTERS_SIGMAS`
noise standard deviations. Smaller significant steps are notes. Several steps: forward
binary segmentation (the found step's columns join `J`, then the scan again), up to
`MAX_STEPS`. A linear drift of the instrument's frame over the rows is tested beside it; a
drift that explains at least as much as the best step is named a drift, never a session.
A file with a session column is scanned within each session.

Every quantity here is numpy on the rows used: no compilation."""

import dataclasses
import math

import numpy as np

TRIM_FRACTION = 0.1
ALPHA = 1e-3  # significance of a step or a drift, corrected for the scan
DRAWS = 1999
FIRST_DRAWS = 199  # the null's first draws; all of them only where p is at most EARLY_P
EARLY_P = 0.05
MAX_STEPS = 3
MATTERS_CV = 0.10  # a suspected session lowers the cross-validated error by this much
MATTERS_SIGMAS = 20.0  # or, with a stated noise, moves by this many noise std
RANK_RTOL = 1e-9

MODEL_TEXT = {
    "station": "a moved instrument station (6 parameters: the instrument's frame)",
    "tool": "a remounted marker set or tool (6 parameters: its frame on the plate)",
    "target": "a bumped target (3 parameters in {P})",
    "pivot": "a moved pivot (3 parameters in {B})",
    "tool point": "a moved tool point (3 parameters in {P})",
    "group level": "a change inside a fixed-leg group (its leg's length, or the instrument, "
                   "changed from that row: 1 parameter)",
}


@dataclasses.dataclass(frozen=True)
class Linearised:
    """A fit's linearisation for the row-order test (see the module).

    Attributes:
        residuals: `(n, m)` whitened residuals of the rows in the fit, in file order.
        jacobian: `(n, m, P)` their Jacobian in the fit's unknowns (whitened).
        models: step model name -> `(n, m, q)` whitened Jacobian of each row's residual in
            the model's parameters (physical units: rad, m), the map applied to a later
            session's rows.
        rows: `(n,)` the rows' spreadsheet row numbers.
        segment: `(n,)` int, each row's session (steps are scanned within each).
        centre: `(n, 3)` the plate origin in {B} at each row (for the move's displacement of
            the platform's centre), or None.
        noise: `(σ_rot rad or None, σ_pos m)` where the noise is stated, else None.
        folds: the cross-validation's fold count (5 when the fit had none).
    """

    residuals: np.ndarray
    jacobian: np.ndarray
    models: dict
    rows: np.ndarray
    segment: np.ndarray
    centre: np.ndarray | None = None
    noise: tuple | None = None
    folds: int = 5


# --- the step models' Jacobians ---------------------------------------------------------


def skew(v: np.ndarray) -> np.ndarray:
    """`(..., 3, 3)` cross-product matrices of `v (..., 3)`: `skew(a) b = a × b`."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1),
                     np.stack([-y, x, z], -1)], -2)  # fmt: skip


def pose_models(rotation: np.ndarray, translation: np.ndarray, sign: float = 1.0) -> dict:
    """Step models of pose residuals `[δt, δrot]` (m, rad; `sign` +1 for measured minus
    predicted, -1 for predicted minus measured) at measured poses `(n, 3, 3)`, `(n, 3)`:
    `{"station": (n, 6, 6), "tool": (n, 6, 6), "target": (n, 6, 3)}`, parameters
    `[rotation vector, translation]` (the target: its translation in {P})."""
    n = len(translation)
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    zero = np.zeros((n, 3, 3))
    # the measured pose mapped by (ω, τ) in {B}: t -> t + ω × t + τ, R -> exp(ω) R
    station = np.concatenate([np.concatenate([-skew(translation), eye], -1),
                              np.concatenate([eye, zero], -1)], -2)  # fmt: skip
    # ... by (ω, τ) in {P}: t -> t + R τ, R -> R exp(ω)
    tool = np.concatenate([np.concatenate([zero, rotation], -1),
                           np.concatenate([rotation, zero], -1)], -2)  # fmt: skip
    return {"station": sign * station, "tool": sign * tool, "target": sign * tool[..., 3:]}


def point_models(rotation: np.ndarray, points: np.ndarray, targets: np.ndarray) -> dict:
    """Step models of target-point residuals (predicted minus measured, `(n, 3K)`) at the
    rows' plate rotations `(n, 3, 3)`, measured points `(n, K, 3)` and targets `(K, 3)` in
    {P}: the station, the marker set (all targets rigidly), and each target alone."""
    n, k = points.shape[:2]
    eye = np.broadcast_to(np.eye(3), (n, k, 3, 3))
    # the measured points mapped by (ω, τ): p -> p + ω × p + τ; the error moves by -(...)
    station = np.concatenate([skew(points), -eye], -1).reshape(n, 3 * k, 6)
    # the targets in {P} mapped by (ω, τ): q -> q + ω × q + τ; the prediction R q moves
    rq = -np.einsum("nij,kjl->nkil", rotation, skew(np.asarray(targets)))
    tool = np.concatenate([rq, np.broadcast_to(rotation[:, None], (n, k, 3, 3))], -1)
    out = {"station": station, "tool": tool.reshape(n, 3 * k, 6)}
    if k > 1:
        for i in range(k):
            g = np.zeros((n, k, 3, 3))
            g[:, i] = rotation
            out[f"target {i + 1}"] = g.reshape(n, 3 * k, 3)
    else:
        out["target"] = tool.reshape(n, 3, 6)[..., 3:]
    return out


def distance_models(rotation, translation, pivot, tool) -> dict:
    """Step models of distance residuals (predicted minus measured, `(n, 1)`): the pivot
    moved in {B} and the tool point moved in {P}, 3 parameters each."""
    v = pivot - np.einsum("nij,j->ni", rotation, tool) - translation
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return {"pivot": u[:, None, :], "tool point": -np.einsum("ni,nij->nj", u, rotation)[:, None]}


# --- the scan ---------------------------------------------------------------------------


def range_basis(jac: np.ndarray) -> np.ndarray:
    """An orthonormal basis `(N, r)` of the range of `jac (N, P)`, N >= P: the left singular
    vectors above `RANK_RTOL` of the largest, from a QR and the SVD of its small factor (the
    same vectors as the SVD of `jac`, a tenth of its time for a tall matrix)."""
    if jac.shape[1] == 0 or not np.any(jac):
        return np.zeros((jac.shape[0], 0))
    if jac.shape[0] < jac.shape[1]:
        u, s, _ = np.linalg.svd(jac, full_matrices=False)
    else:
        q, r = np.linalg.qr(jac)
        ur, s, _ = np.linalg.svd(r)
        u = q @ ur
    return u[:, s > RANK_RTOL * s[0]]


def _candidates(segment: np.ndarray, q: int, m: int) -> np.ndarray:
    """The positions (0-based among the rows in the fit) of every candidate first row of a
    later session: within each segment, at least the trim on each side."""
    out = []
    need = max(3, math.ceil(2 * q / m) + 1)
    for k in np.unique(segment):
        idx = np.flatnonzero(segment == k)
        trim = max(need, math.ceil(TRIM_FRACTION * len(idx)))
        out += [int(idx[a]) for a in range(trim, len(idx) - trim + 1)]
    return np.array(out, int)


def _tail_sums(a: np.ndarray, segment: np.ndarray, axis: int) -> np.ndarray:
    """Sums of `a` along its row `axis` from each row to the end of that row's segment."""
    a = np.moveaxis(a, axis, 0)
    out = np.empty_like(a)
    for k in np.unique(segment):
        idx = np.flatnonzero(segment == k)
        out[idx] = np.cumsum(a[idx][::-1], axis=0)[::-1]
    return np.moveaxis(out, 0, axis)


def tail_mask(segment: np.ndarray, position: int) -> np.ndarray:
    """`(n,)` the rows of `position`'s segment from `position` on."""
    idx = np.arange(len(segment))
    return (segment == segment[position]) & (idx >= position)


class _Scan:
    """The step statistics of one model at every candidate, for the observed residual and
    for the null draws (see the module): cumulative sums, no refit."""

    def __init__(self, g: np.ndarray, basis: np.ndarray, positions, segment, m: int):
        n, _, q = g.shape
        self.q, self.positions, self.segment, self.g = q, positions, segment, g
        gtg = np.einsum("nmq,nmr->nqr", g, g)
        qg = np.einsum("nmk,nmq->nkq", basis.reshape(n, m, -1), g)  # (n, r, q)
        t = _tail_sums(gtg, segment, 0)[positions]
        c = _tail_sums(qg, segment, 0)[positions]
        a = t - np.einsum("skq,skr->sqr", c, c)
        self.a_pinv = np.linalg.pinv(a, rcond=1e-10, hermitian=True)  # (S, q, q)
        w, v = np.linalg.eigh(0.5 * (self.a_pinv + np.swapaxes(self.a_pinv, -1, -2)))
        self.root = v * np.sqrt(np.maximum(w, 0.0))[..., None, :]  # A⁺ = root rootᵀ

    def delta_rss(self, r: np.ndarray) -> np.ndarray:
        """`(..., S)` ΔRSS at every candidate for residuals `r (..., n, m)`."""
        per_row = np.einsum("...nm,nmq->...nq", r, self.g)
        score = _tail_sums(per_row, self.segment, -2)[..., self.positions, :]
        return np.sum(np.einsum("...sq,sqk->...sk", score, self.root) ** 2, axis=-1)

    def tail(self, s: int) -> np.ndarray:
        return tail_mask(self.segment, int(self.positions[s]))

    def estimate(self, r: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
        """`(θ, A⁺)`: the step's least-squares parameters at candidate index `s`."""
        score = np.einsum("n,nm,nmq->q", self.tail(s), r, self.g)
        return -self.a_pinv[s] @ score, self.a_pinv[s]


class _NullDraws:
    """The null's standard normal residuals `(k, n, m)`, drawn as far as asked (the same
    numbers as `rng.standard_normal((draws, n, m))`, whose first `k` they are: a scan that
    stops at `FIRST_DRAWS` draws a tenth of them, 3 ms rather than 38 ms at 108 rows)."""

    def __init__(self, rng, n: int, m: int):
        self.rng, self.z = rng, np.zeros((0, n, m))

    def first(self, k: int) -> np.ndarray:
        if k > len(self.z):
            more = self.rng.standard_normal((k - len(self.z),) + self.z.shape[1:])
            self.z = np.concatenate([self.z, more])
        return self.z[:k]


def _f_stat(delta, rss, q, dof):
    return (delta / q) / np.maximum(rss - delta, 1e-300) * max(dof - q, 1)


def _drift_model(g: np.ndarray, segment: np.ndarray) -> np.ndarray:
    """The station model's columns times each row's centred position in its segment: a
    frame that moves linearly over the rows."""
    ramp = np.zeros(len(segment))
    for k in np.unique(segment):
        idx = np.flatnonzero(segment == k)
        ramp[idx] = (np.arange(len(idx)) - (len(idx) - 1) / 2) / max(len(idx), 1)
    return g * ramp[:, None, None]


def _linear_cv(r: np.ndarray, x: np.ndarray, folds: int) -> float:
    """RMS held-out whitened residual when the linearisation `r + X δ` is refitted on the
    other folds' rows (rows dealt in turn, as the fit's cross-validation)."""
    n, m = r.shape
    fold = np.arange(n) % folds
    held = np.zeros((n, m))
    for k in range(folds):
        tr, te = fold != k, fold == k
        a = x[tr].reshape(-1, x.shape[-1])
        d = np.linalg.lstsq(a, -r[tr].ravel(), rcond=1e-10)[0] if a.shape[1] else np.zeros(0)
        held[te] = r[te] + (x[te] @ d if a.shape[1] else 0.0)
    return float(np.sqrt(np.mean(held**2)))


def _describe(name: str, theta: np.ndarray, cov: np.ndarray, centre, noise) -> dict:
    """The move of a step: rotation (rad) and translation (m), their std, its displacement of
    the platform's centre and its size in noise standard deviations."""
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out = {"parameters": theta.tolist(), "std": sd.tolist()}
    if len(theta) == 6:
        w, t = theta[:3], theta[3:]
        out["rotation_rad"] = float(np.linalg.norm(w))
        out["translation_m"] = float(np.linalg.norm(t))
        disp = t if centre is None or name != "station" else t + np.cross(w, centre)
    else:
        w, disp = None, theta
        out["translation_m"] = float(np.linalg.norm(theta))
    out["centre_displacement_m"] = float(np.linalg.norm(disp))
    if noise is not None:
        rot_sd, pos_sd = noise
        sig = [float(np.linalg.norm(disp)) / pos_sd] if pos_sd else []
        if w is not None and rot_sd:
            sig.append(float(np.linalg.norm(w)) / rot_sd)
        out["noise_sigmas"] = max(sig) if sig else None
    return out


def test_row_order(lin: Linearised, *, draws: int = DRAWS, alpha: float = ALPHA,
                   max_steps: int = 1, seed: int = 0) -> dict:  # fmt: skip
    """The row-order test of a fit's linearisation (see the module).

    Returns the JSON block: `{"tested", "rows", "draws", "alpha", "p_value" (the first
    scan's), "steps" [...], "notes" [...], "drift" {...}, "suspected" (bool)}`; each step
    `{"row_index" (`lin.rows` of its first row: 0-based into the measurements), "position"
    (0-based among the rows in the fit), "model",
    "p_value", "f", "chi_square_share", "cv_reduction", "matters", "suspected_session",
    "parameters", "std", "rotation_rad", "translation_m", "centre_displacement_m",
    "noise_sigmas"}`."""
    r0, jac = np.asarray(lin.residuals, float), np.asarray(lin.jacobian, float)
    n, m = r0.shape
    out = {"tested": False, "rows": int(n), "draws": int(draws), "alpha": alpha, "steps": [],
           "notes": [], "drift": None, "suspected": False}  # fmt: skip
    models = {k: np.asarray(v, float) for k, v in lin.models.items()}
    if not models or n < 10:
        out["skipped"] = f"{n} rows: too few to test the row order"
        return out
    null = _NullDraws(np.random.default_rng(seed), n, m)
    x = jac.reshape(n, m, -1)
    folds = max(int(lin.folds or 5), 2)
    base_cv = None
    for step in range(max_steps):
        basis = range_basis(x.reshape(n * m, -1))
        flat = r0.ravel()
        r = (flat - basis @ (basis.T @ flat)).reshape(n, m)
        dof = n * m - basis.shape[1]
        rss = float(np.sum(r**2))
        scans = {}
        for name, g in models.items():
            cands = _candidates(lin.segment, g.shape[-1], m)
            if len(cands) and dof > g.shape[-1] + 1:
                scans[name] = _Scan(g, basis, cands, lin.segment, m)
        if not scans:
            out["skipped"] = "too few rows a side to test the row order"
            return out
        best, per_model = None, {}
        for name, sc in scans.items():
            dr = sc.delta_rss(r)
            f = _f_stat(dr, rss, sc.q, dof)
            i = int(np.argmax(f))
            per_model[name] = {"row_index": int(lin.rows[sc.positions[i]]), "f": float(f[i]),
                               "chi_square_share": float(dr[i]) / max(rss, 1e-300)}
            if best is None or f[i] > best[0]:
                best = (float(f[i]), name, i, float(dr[i]))
        if step == 0:
            out["models"] = per_model  # each model's best first row
        f_best, name, i, delta = best
        # the null: a few draws first, all of them only where the step is not clearly absent
        used_draws = 0
        for stop in (min(FIRST_DRAWS, draws), draws):
            if stop <= used_draws:
                continue
            zz = null.first(stop).reshape(stop, -1)
            zn = (zz - (zz @ basis) @ basis.T).reshape(stop, n, m)
            rss_null = np.sum(zn**2, axis=(1, 2))
            null_max = np.zeros(stop)
            for sc in scans.values():
                f_null = _f_stat(sc.delta_rss(zn), rss_null[:, None], sc.q, dof)
                null_max = np.maximum(null_max, f_null.max(axis=1))
            used_draws = stop
            p = float((1 + np.sum(null_max >= f_best)) / (1 + stop))
            if p > EARLY_P:
                break
        out["tested"] = True
        if step == 0:
            out["p_value"], out["f"], out["draws"] = p, f_best, int(used_draws)
            drift = _drift(models, lin.segment, r, zn, basis, rss, rss_null, dof, n, m)
            out["drift"] = drift
            if drift and drift["p_value"] < alpha and drift["delta_rss"] >= delta:
                drift["named"] = True
                drift.pop("delta_rss")
                return out
            if drift:
                drift.pop("delta_rss")
        if p >= alpha:
            break
        sc = scans[name]
        theta, a_pinv = sc.estimate(r, i)
        sigma2 = (rss - delta) / max(dof - sc.q, 1)
        g_step = models[name] * sc.tail(i)[:, None, None]
        if base_cv is None:
            base_cv = _linear_cv(r0, x, folds)
        x_new = np.concatenate([x, g_step], -1)
        cv_with = _linear_cv(r0, x_new, folds)
        entry = {
            "row_index": int(lin.rows[sc.positions[i]]), "position": int(sc.positions[i]),
            "model": name, "p_value": p, "f": f_best, "chi_square_share": delta / max(rss, 1e-300),
            "cv_reduction": 1.0 - cv_with / base_cv if base_cv > 0 else 0.0,
            **_describe(name.split(" ")[0] if name.startswith("target") else name, theta,
                        sigma2 * a_pinv if lin.noise is None else a_pinv,
                        None if lin.centre is None else lin.centre[sc.tail(i)].mean(0),
                        lin.noise),
        }  # fmt: skip
        big = entry.get("noise_sigmas") is not None and entry["noise_sigmas"] >= MATTERS_SIGMAS
        entry["matters"] = bool(entry["cv_reduction"] >= MATTERS_CV or big)
        entry["suspected_session"] = entry["matters"]
        (out["steps"] if entry["matters"] else out["notes"]).append(entry)
        x, base_cv = x_new, cv_with
    out["suspected"] = bool(out["steps"])
    out["steps"].sort(key=lambda e: e["position"])
    return out


def _drift(models, segment, r, zn, basis, rss, rss_null, dof, n, m) -> dict | None:
    """The linear drift of the instrument's frame over the rows: its F, its p from the same
    null draws, and its ΔRSS (for the comparison with the best step)."""
    g = models.get("station", models.get("pivot"))
    if g is None:
        return None
    d = _drift_model(g, segment)
    dp = d.reshape(n * m, -1)
    dp = dp - basis @ (basis.T @ dp)
    q = np.linalg.matrix_rank(dp)
    if q == 0 or dof <= q + 1:
        return None
    pinv = np.linalg.pinv(dp.T @ dp, rcond=1e-10, hermitian=True)

    def delta(res):
        s = res.reshape(*res.shape[:-2], -1) @ dp
        return np.einsum("...q,qk,...k->...", s, pinv, s)

    dr = float(delta(r))
    f = float(_f_stat(dr, rss, q, dof))
    p = float((1 + np.sum(_f_stat(delta(zn), rss_null, q, dof) >= f)) / (1 + len(zn)))
    return {"f": f, "p_value": p, "chi_square_share": dr / max(rss, 1e-300), "named": False,
            "delta_rss": dr}  # fmt: skip


def first_row(e: dict, rows=None) -> int:
    """A step's first row: the spreadsheet row with `rows` (row numbers of the
    measurements), else 1-based."""
    return int(rows[e["row_index"]]) if rows is not None else e["row_index"] + 1


def step_lines(result: dict, method: str, rows=None, has_sessions: bool = False) -> list[str]:
    """The warning lines of a row-order result: one a suspected step, one for a named
    drift (`rows`: the measurements' spreadsheet row numbers)."""
    lines = []
    for e in result.get("steps", []):
        move = (f"rotation {np.degrees(e['rotation_rad']):.3g} deg, " if "rotation_rad" in e
                else "") + f"translation {1e3 * e['translation_m']:.3g} mm"
        if e["model"] == "group level":
            move = f"the leg's length changed by {1e3 * e['translation_m']:.3g} mm"
        fix = {"per-leg": "the per-leg method cannot fit sessions: calibrate with --method "
                          "output-error or joint and a session column, or --sessions auto",
               "verify": "the instrument moved during these rows: add a session column and "
                         "score each session by its own frame (--estimate-frame per file)"
               }.get(method, "add a session column (a new label from that row on), or pass "
                             "--sessions auto")  # fmt: skip
        lines.append(
            f"the rows change from row {first_row(e, rows)} on: a suspected new session, "
            f"{MODEL_TEXT.get(e['model'], MODEL_TEXT.get(e['model'].split(' ')[0]))}"
            + (f" ({e['model']})" if e["model"].startswith("target ") else "")
            + f", {move}; it explains {100 * e['chi_square_share']:.3g} % of the residuals' "
            f"sum of squares and cuts the cross-validated error by "
            f"{100 * e['cv_reduction']:.3g} % (p <= "
            f"{max(e['p_value'], 1 / (1 + result['draws'])):.2g}, corrected for the "
            f"{result['rows']} rows scanned); {fix}"
            + (f" (the file is sorted by leg and the step falls where leg "
               f"{e['leg_group_start']}'s group starts: that leg's own error can look like a "
               "step; shuffle or interleave the groups when measuring)"
               if e.get("leg_group_start") else "")  # fmt: skip
        )
    d = result.get("drift")
    if d and d.get("named"):
        lines.append(
            f"the residuals drift over the rows: a frame that moves steadily explains "
            f"{100 * d['chi_square_share']:.3g} % of chi2 (p {d['p_value']:.2g}); a slow "
            "drift (temperature, a creeping stand), not a session: re-measure with the "
            "instrument settled, or in shorter sessions"
            + (" within each session" if has_sessions else "")
        )
    return lines


def note_lines(result: dict, rows=None) -> list[str]:
    """Lines for the significant steps too small to matter."""
    return [f"a small step at row {first_row(e, rows)} ({e['model']}) is significant but of no "
            f"practical consequence: {100 * e['chi_square_share']:.2g} % of chi2, "
            f"{100 * e['cv_reduction']:.2g} % of the cross-validated error"
            for e in result.get("notes", [])]  # fmt: skip
