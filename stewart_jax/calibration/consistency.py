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
`sqrt(measured² - expected²)` RMS. Full poses: position and orientation apart.

The noise from the fit residuals holds whatever the model could not fit at the calibration's
own rows, so an unmodelled error shows there only where the held-back rows differ from the
calibration's (another region of the workspace); with the instrument's noise given
(`calibrate --pose-noise`), it shows wherever it is larger than the noise.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ..model.geometry import Geometry, as_float64
from ..model.kinematics import forward_kinematics
from ..numerics.store import stored_jit

CONFIDENCE_Z = 2.326  # one-sided 99 % of the standard normal


def _rotation_vector(r):
    """Rotation vector `(..., 3)` of rotation matrices near the identity (exact for any
    angle below pi: the axis times the angle from atan2)."""
    v = 0.5 * jnp.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                         r[..., 1, 0] - r[..., 0, 1]], axis=-1)  # fmt: skip
    s = jnp.linalg.norm(v, axis=-1, keepdims=True)
    c = 0.5 * (jnp.trace(r, axis1=-2, axis2=-1)[..., None] - 1.0)
    angle = jnp.arctan2(s, c)
    return jnp.where(s > 0, v * angle / jnp.where(s > 0, s, 1.0), v)


@stored_jit
def pose_residual_vectors(geometry: Geometry, commands, rotation, translation):
    """`(position (n, 3) m, rotation (n, 3) rad, valid (n,))`: the FK pose of `geometry` at
    each row's readings (continued from the measured pose) less the measured pose, per axis
    of {B} (the rotation as the rotation vector of `R_fk R_measuredᵀ`).

    Conventions:
        - Frame: {B} (the measurements'); axes of {B}.
        - Units: Metres, radians.
        - Shape: `commands (n, 6)`, `rotation (n, 3, 3)`, `translation (n, 3)`.
        - Paper: Section 4.2's verification, per axis (beyond the paper).
    """
    geometry = as_float64(geometry)
    fk = forward_kinematics(geometry, commands, (rotation, translation))
    position = fk.translation - translation
    rot = _rotation_vector(jnp.einsum("nij,nkj->nik", fk.rotation, rotation))
    valid = fk.valid
    return (jnp.where(valid[:, None], position, jnp.nan),
            jnp.where(valid[:, None], rot, jnp.nan), valid)  # fmt: skip


def noise_from_fit(geometry: Geometry, commands, rotation, translation, parameters: int,
                   machine: tuple[float | None, float | None] | None = None) -> dict:
    """The instrument's noise per axis of {B} from a calibration's pose residuals at its own
    rows. A fit of the pose residuals themselves (output-error: `machine` None) draws them
    below the noise: their RMS per axis is scaled by `sqrt(6 n / (6 n - parameters))`. A fit
    of other residuals (the joint and per-leg methods' leg lengths) leaves the machine's
    error in them: the predicted machine RMS `machine = (position m, orientation rad)` is
    taken out in quadrature (each axis in proportion; none left when it is larger)."""
    pos, rot, valid = jax.device_get(pose_residual_vectors(geometry, commands, rotation,
                                                           translation))  # fmt: skip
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


def noise_given(pose_noise: tuple[float, float]) -> dict:
    """The instrument's noise as given: `(σ_rot rad, σ_pos m)` per axis."""
    return {"kind": "poses", "source": "given (--pose-noise)", "rows": None,
            "position_std_m": [float(pose_noise[1])] * 3,
            "rotation_std_rad": [float(pose_noise[0])] * 3}  # fmt: skip


def expected_error(noise: dict, predicted: dict | None) -> dict:
    """The RMS error expected on held-back rows (position m, orientation rad): the noise's
    and the predicted machine error's in quadrature (`predicted`: the calibration's
    `pos_err_rms_m`, `rot_err_rms_rad`; without it, the noise alone), with the parts."""
    noise_pos = float(np.sqrt(np.sum(np.square(noise["position_std_m"]))))
    noise_rot = float(np.sqrt(np.sum(np.square(noise["rotation_std_rad"]))))
    machine_pos = float((predicted or {}).get("pos_err_rms_m") or 0.0)
    machine_rot = float((predicted or {}).get("rot_err_rms_rad") or 0.0)
    return {"position_rms_m": float(np.hypot(noise_pos, machine_pos)),
            "rotation_rms_rad": float(np.hypot(noise_rot, machine_rot)),
            "instrument_position_rms_m": noise_pos, "instrument_rotation_rms_rad": noise_rot,
            "machine_position_rms_m": machine_pos, "machine_rotation_rms_rad": machine_rot,
            "noise_source": noise["source"]}  # fmt: skip


def _chi_square_bound(dof: int) -> float:
    """The 99 % upper bound of χ²(dof) / dof (Wilson-Hilferty)."""
    a = 2.0 / (9.0 * dof)
    return (1.0 - a + CONFIDENCE_Z * np.sqrt(a)) ** 3


def consistency(position_m: np.ndarray, rotation_rad: np.ndarray, expected: dict) -> dict:
    """Whether held-back errors (norms, `(n,)` each, NaN for rows not reached) are what the
    instrument's noise and the predicted machine error explain: per quantity the measured
    RMS, the expected RMS, the bound (99 %, 3 n components) and the unmodelled error
    `sqrt(measured² - expected²)` where the bound is passed (else 0); and one line."""
    out = {}
    for name, values, unit in (("position", position_m, "m"), ("rotation", rotation_rad, "rad")):
        v = np.asarray(values, np.float64)
        v = v[np.isfinite(v)]
        measured = float(np.sqrt(np.mean(v**2))) if len(v) else float("nan")
        want = expected[f"{name}_rms_{unit}"]
        bound = want * float(np.sqrt(_chi_square_bound(3 * max(len(v), 1))))
        beyond = bool(measured > bound)
        unmodelled = float(np.sqrt(measured**2 - want**2)) if beyond else 0.0
        out[name] = {"measured_rms": measured, "expected_rms": want, "bound_rms": bound,
                     "consistent": not beyond, "unmodelled_rms": unmodelled}  # fmt: skip
    ok = out["position"]["consistent"] and out["rotation"]["consistent"]
    if ok:
        p, r = out["position"], out["rotation"]
        text = (f"consistent: the measured error (RMS {p['measured_rms']:.3g} m, "
                f"{r['measured_rms']:.3g} rad) is what the instrument's noise and the predicted "
                f"machine error explain (expected {p['expected_rms']:.3g} m, "
                f"{r['expected_rms']:.3g} rad)")  # fmt: skip
    else:
        text = (f"an unmodelled error of about {out['position']['unmodelled_rms']:.3g} m and "
                f"{out['rotation']['unmodelled_rms']:.3g} rad RMS beyond the instrument's noise "
                "and the predicted machine error (measured RMS "
                f"{out['position']['measured_rms']:.3g} m, {out['rotation']['measured_rms']:.3g} "
                f"rad; expected {out['position']['expected_rms']:.3g} m, "
                f"{out['rotation']['expected_rms']:.3g} rad)")  # fmt: skip
    return {"consistent": ok, **out, "text": text}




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
    return {"noise": noise, "predicted_machine_rms": {"position_m": machine_position_rms_m,
                                                      "rotation_rad": machine_rotation_rms_rad}}


def held_back_check(instrument: dict, position_m, rotation_rad) -> dict:
    """`verify`'s check of held-back full poses against a calibration's `instrument` block
    (`instrument_block`): `{"expected": expected_error(...), **consistency(...)}`."""
    machine = instrument.get("predicted_machine_rms") or {}
    expected = expected_error(instrument["noise"], {"pos_err_rms_m": machine.get("position_m"),
                                                    "rot_err_rms_rad": machine.get("rotation_rad")})
    return {"expected": expected, **consistency(position_m, rotation_rad, expected)}
