"""Is a held-back error what the instrument and the calibration explain? (`verify`)

A measured verification error mixes two things: the instrument's own noise, in every held-back
measurement, and the machine's error under the calibrated geometry. The calibration knows
both parts' sizes: the instrument's noise per axis, from its fit residuals (or as given,
`pose_noise`), and its predicted machine error (the parameter covariance propagated to the
poses). The error expected on held-back rows is their sum in quadrature,

    E|e|² = σ_x² + σ_y² + σ_z² + (predicted machine RMS)²,

and the measured RMS is consistent with it when it is within the sampling spread of `n`
held-back rows (a chi-square bound at 99 %, three components a row); beyond it, the data
carry an error the model lacks (a joint's compliance, a bent leg, a wrong frame), of about
`sqrt(measured² - expected²)` RMS. Full poses: position and orientation apart; tracker
points: a target's position; distances: the distance.

The noise from the fit residuals holds whatever the model could not fit at the calibration's
own rows, so an unmodelled error shows there only where the held-back rows differ from the
calibration's (another region of the workspace); with the instrument's noise given
(`calibrate --pose-noise`), it shows wherever it is larger than the noise.
"""

import jax
import numpy as np

from ..campaign.frames import rotation_vector
from ..model.geometry import Geometry, as_float64

CONFIDENCE_Z = 2.326  # one-sided 99 % of the standard normal


FK_TOLERANCE_M = 1e-12  # a row's leg residuals after the Newton steps (else not valid)
FK_STEPS = 12


def _exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices `(n, 3, 3)` of rotation vectors `w (n, 3)` (Rodrigues)."""
    theta = np.linalg.norm(w, axis=-1)[:, None, None]
    k = np.zeros(w.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    safe = np.where(theta > 0, theta, 1.0)
    a = np.where(theta > 0, np.sin(theta) / safe, 1.0)
    b = np.where(theta > 0, (1.0 - np.cos(theta)) / safe**2, 0.5)
    return np.eye(3) + a * k + b * (k @ k)


def pose_residual_vectors(geometry: Geometry, commands, rotation, translation):
    """`(position (n, 3) m, rotation (n, 3) rad, valid (n,))`: the FK pose of `geometry` at
    each row's readings (continued from the measured pose) less the measured pose, per axis
    of {B} (the rotation as the rotation vector of `R_fk R_measuredᵀ`); NaN where not valid.

    Newton's method on the six leg equations from the measured pose, with the multiplicative
    update `R <- exp(δ) R` of `model.kinematics`, in numpy: a calibration's rows are within
    the instrument's noise of their FK poses, so it converges in two or three steps, and a
    diagnostic run once a calibration compiles no program of its own (an FK program is
    about 6k lines of HLO and 3 s of a cold `calibrate`). `valid`: every leg residual below
    `FK_TOLERANCE_M` after at most `FK_STEPS` steps.

    Conventions:
        - Frame: {B} (the measurements'); axes of {B}.
        - Units: Metres, radians.
        - Shape: `commands (n, 6)`, `rotation (n, 3, 3)`, `translation (n, 3)`.
        - Paper: Problem 1 (FK) from the measured pose; section 4.2's verification, per axis
          (beyond the paper).
    """
    g = jax.tree.map(lambda a: np.asarray(a, np.float64), as_float64(geometry))
    lengths = (1.0 + g.scale) * np.asarray(commands, np.float64) + g.offsets
    r_meas = np.asarray(rotation, np.float64)
    t_meas = np.asarray(translation, np.float64)
    r, t = r_meas.copy(), t_meas.copy()
    for _ in range(FK_STEPS):
        rp = np.einsum("nij,kj->nki", r, g.plate)  # R p_i, (n, 6, 3)
        u = g.base[None] - rp - t[:, None]
        norm = np.linalg.norm(u, axis=-1)
        residual = norm - lengths
        if np.all(np.abs(residual) <= FK_TOLERANCE_M) or not np.isfinite(residual).any():
            break
        e = u / norm[..., None]
        # d L_i / d[δ, t] = [-(R p_i × e_i), -e_i] for R <- exp(δ) R, t <- t + dt
        jac = np.concatenate([-np.cross(rp, e), -e], axis=-1)
        bad = ~(np.isfinite(jac).all(axis=(1, 2)) & np.isfinite(residual).all(axis=1))
        jac[bad], residual[bad] = np.eye(6), 0.0
        try:
            step = np.linalg.solve(jac, -residual[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular row: its least-norm step
            step = np.einsum("nij,nj->ni", np.linalg.pinv(jac), -residual)
        step[bad] = np.nan
        r, t = _exp(step[:, :3]) @ r, t + step[:, 3:]
    norm = np.linalg.norm(g.base[None] - np.einsum("nij,kj->nki", r, g.plate) - t[:, None],
                          axis=-1)  # fmt: skip
    valid = np.all(np.abs(norm - lengths) <= FK_TOLERANCE_M, axis=-1)
    position = t - t_meas
    rot = rotation_vector(np.einsum("nij,nkj->nik", r, r_meas))
    return (np.where(valid[:, None], position, np.nan),
            np.where(valid[:, None], rot, np.nan), valid)  # fmt: skip


def noise_from_fit(geometry: Geometry, commands, rotation, translation, parameters: int,
                   machine: tuple[float | None, float | None] | None = None) -> dict:
    """The instrument's noise per axis of {B} from a calibration's pose residuals at its own
    rows. A fit of the pose residuals themselves (output-error: `machine` None) draws them
    below the noise: their RMS per axis is scaled by `sqrt(6 n / (6 n - parameters))`. A fit
    of other residuals (the joint and per-leg methods' leg lengths) leaves the machine's
    error in them: the predicted machine RMS `machine = (position m, orientation rad)` is
    taken out in quadrature (each axis in proportion; none left when it is larger)."""
    pos, rot, valid = pose_residual_vectors(geometry, commands, rotation, translation)
    pos, rot = np.asarray(pos)[valid], np.asarray(rot)[valid]
    n = len(pos)
    pos_std, rot_std = np.sqrt(np.mean(pos**2, axis=0)), np.sqrt(np.mean(rot**2, axis=0))
    if machine is None:
        factor = np.sqrt(6 * n / max(6 * n - parameters, 1))
        pos_std, rot_std = pos_std * factor, rot_std * factor
        source = "fit residuals"
    else:
        def less(std, rms):
            total = float(np.sqrt(np.sum(std**2)))
            keep = np.sqrt(max(total**2 - float(rms or 0.0) ** 2, 0.0)) / total if total else 0.0
            return std * keep

        pos_std, rot_std = less(pos_std, machine[0]), less(rot_std, machine[1])
        source = "fit residuals less the predicted machine error"
    return {"kind": "poses", "source": source, "rows": int(n),
            "position_std_m": pos_std.tolist(), "rotation_std_rad": rot_std.tolist()}  # fmt: skip


def noise_given(pose_noise: tuple[float, float], source: str = "given (--pose-noise)") -> dict:
    """The instrument's noise as given: `(σ_rot rad, σ_pos m)` per axis."""
    return {"kind": "poses", "source": source, "rows": None,
            "position_std_m": [float(pose_noise[1])] * 3,
            "rotation_std_rad": [float(pose_noise[0])] * 3}  # fmt: skip


# per measurement kind: (quantity, noise key, predicted-machine key, components, unit)
QUANTITIES = {
    "poses": (("position", "position_std_m", "position_m", 3, "m"),
              ("rotation", "rotation_std_rad", "rotation_rad", 3, "rad")),
    "points": (("target position", "position_std_m", "position_m", 3, "m"),),
    "distances": (("distance", "distance_std_m", "distance_m", 1, "m"),),
}  # fmt: skip


def expected_error(instrument: dict) -> dict:
    """The RMS error expected on held-back rows, per quantity of the measurement kind (full
    poses: position m and orientation rad; points: a target's position; distances: the
    distance): the instrument's noise (per axis, summed) and the predicted machine error
    (`instrument["predicted_machine_rms"]`; 0 where not predicted) in quadrature."""
    noise = instrument["noise"]
    machine = instrument.get("predicted_machine_rms") or {}
    # the prediction is at the calibration's own rows; at new rows a fit's error is larger,
    # by about n / (n - p) in variance for n residual components and p parameters
    held_back = float(np.sqrt(instrument.get("held_back_factor", 1.0)))
    out = {}
    for name, noise_key, machine_key, components, unit in QUANTITIES[noise["kind"]]:
        noise_rms = float(np.sqrt(np.sum(np.square(noise[noise_key]))))
        machine_rms = float(machine.get(machine_key) or 0.0) * held_back
        out[name] = {"expected_rms": float(np.hypot(noise_rms, machine_rms)),
                     "instrument_rms": noise_rms, "machine_rms": machine_rms, "unit": unit,
                     "components": components}  # fmt: skip
    return {"kind": noise["kind"], "noise_source": noise["source"], "quantities": out}


def _chi_square_bound(dof: int) -> float:
    """The 99 % upper bound of χ²(dof) / dof (Wilson-Hilferty)."""
    a = 2.0 / (9.0 * dof)
    return (1.0 - a + CONFIDENCE_Z * np.sqrt(a)) ** 3


def consistency(errors: dict, expected: dict) -> dict:
    """Whether held-back errors (`{quantity: norms (n,)}`, NaN for rows not reached) are
    what the instrument's noise and the predicted machine error explain (`expected_error`):
    per quantity the measured RMS, the expected RMS, the bound (99 %: the chi-square of the
    n errors' components) and the unmodelled error `sqrt(measured² - expected²)` where the
    bound is passed (else 0); and one line."""
    out = {}
    for name, e in expected["quantities"].items():
        v = np.asarray(errors[name], np.float64)
        v = v[np.isfinite(v)]
        measured = float(np.sqrt(np.mean(v**2))) if len(v) else float("nan")
        want = e["expected_rms"]
        bound = want * float(np.sqrt(_chi_square_bound(e["components"] * max(len(v), 1))))
        beyond = bool(measured > bound)
        unmodelled = float(np.sqrt(measured**2 - want**2)) if beyond else 0.0
        out[name] = {"measured_rms": measured, "expected_rms": want, "bound_rms": bound,
                     "consistent": not beyond, "unmodelled_rms": unmodelled,
                     "unit": e["unit"], "rows": int(len(v))}  # fmt: skip
    ok = all(q["consistent"] for q in out.values())

    def listed(key):
        return ", ".join(f"{q[key]:.3g} {q['unit']} {name}" for name, q in out.items())

    if ok:
        text = (f"consistent: the measured error (RMS {listed('measured_rms')}) is what the "
                "instrument's noise and the predicted machine error explain (expected "
                f"{listed('expected_rms')})")  # fmt: skip
    else:
        text = (f"an unmodelled error of about {listed('unmodelled_rms')} RMS beyond the "
                "instrument's noise and the predicted machine error (measured "
                f"{listed('measured_rms')}; expected {listed('expected_rms')})")  # fmt: skip
    return {"consistent": ok, "quantities": out, "text": text}


def instrument_block(geometry: Geometry, measurements, used, parameters: int,
                     pose_noise, machine_position_rms_m, machine_rotation_rms_rad, *,
                     fits_poses: bool) -> dict:
    """What a calibration of full poses stores for `verify` (its JSON's `"instrument"`): the
    instrument's noise per axis (`pose_noise` as given, else from the fit residuals at the
    rows `used` (indices) of `measurements` in {B}, `parameters` fitted, `fits_poses` for a
    fit of the pose residuals themselves: see `noise_from_fit`) and the predicted machine
    error's RMS (position m, orientation rad; None where not predicted)."""
    if pose_noise is not None:
        noise = noise_given(pose_noise)
    else:
        idx = np.asarray(used, int)
        machine = None if fits_poses else (machine_position_rms_m, machine_rotation_rms_rad)
        noise = noise_from_fit(geometry, *(np.asarray(a, np.float64)[idx] for a in (
            measurements.commands, measurements.rotation, measurements.translation)),
            parameters, machine)  # fmt: skip
    n = 6 * len(np.asarray(used))
    return {"noise": noise, "predicted_machine_rms": {"position_m": machine_position_rms_m,
                                                      "rotation_rad": machine_rotation_rms_rad},
            "held_back_factor": n / max(n - parameters, 1)}  # fmt: skip


def residual_noise(kind: str, residuals: np.ndarray, used, dof: int) -> dict:
    """The instrument's noise from an output-error fit of points or distances: its residuals
    `(N, m)` (targets' x, y, z in turn; or the distance) at the rows `used`, RMS per axis
    scaled by `sqrt(n m / dof)` for what the fit took from them (the same ratio is the
    instrument block's `held_back_factor`)."""
    r = np.asarray(residuals, np.float64)[np.asarray(used, int)]
    factor = np.sqrt(r.size / max(dof, 1))
    if kind == "points":
        std = np.sqrt(np.mean(r.reshape(len(r), -1, 3) ** 2, axis=(0, 1))) * factor
        noise = {"position_std_m": std.tolist()}
    else:
        noise = {"distance_std_m": [float(np.sqrt(np.mean(r**2)) * factor)]}
    return {"kind": kind, "source": "fit residuals", "rows": int(len(r)), **noise}


def with_noise(instrument: dict, noise: dict) -> dict:
    """`instrument` with the instrument's noise as given (`noise`, of the same kind); where
    the calibration's predicted machine error scaled with the noise its fit estimated
    (`machine_scales_with_noise`: a covariance of the fit residuals' sigma), it scales with
    the given noise instead."""
    out = {**instrument, "noise": noise}
    if instrument.get("machine_scales_with_noise"):
        machine = dict(instrument.get("predicted_machine_rms") or {})
        for _, noise_key, machine_key, _, _ in QUANTITIES[noise["kind"]]:
            was = float(np.sqrt(np.sum(np.square(instrument["noise"][noise_key]))))
            now = float(np.sqrt(np.sum(np.square(noise[noise_key]))))
            if machine.get(machine_key) is not None and was > 0:
                machine[machine_key] = machine[machine_key] * now / was
        out["predicted_machine_rms"] = machine
    return out


def held_back_check(instrument: dict, errors: dict) -> dict:
    """`verify`'s check of held-back rows against a calibration's `instrument` block
    (`instrument_block`, or `residual_noise` with the predicted machine RMS):
    `{"expected": expected_error(...), **consistency(...)}`."""
    expected = expected_error(instrument)
    return {"expected": expected, **consistency(errors, expected)}
