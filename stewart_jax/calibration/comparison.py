"""`compare_models`: does the data support the reading-scale model? Both models are fitted
and cross-validated; the scale model must lower the held-out error (the joint method's leg
residual, the output-error method's weighted error of the measured quantity) by
`SCALE_SUPPORT_GAIN` to be preferred."""



from ..campaign.measurement import Measurements
from ..model.geometry import Geometry
from .front import calibrate

SCALE_SUPPORT_GAIN = 0.05  # the scale model must lower the CV residual by 5 % to be preferred


def compare_models(
    nominal: Geometry | None, measurements: Measurements, *, folds: int = 5, **kwargs
) -> dict:
    """Calibrate with the geometric model (7 parameters a leg) and the reading-scale model
    (8), joint or output-error method, each with a `folds`-fold cross-validated error, and
    say which the data support: the scale model when it lowers the cross-validated error by
    at least `SCALE_SUPPORT_GAIN` (5 %), else the geometric model (fewer parameters). The
    error compared: the RMS leg residual (joint), the RMS of the weighted errors of the
    measured quantity (output-error: the fit's own weighting; for poses position in m and
    rotation times the rotation length, or both divided by the pose noise).

    Returns `{"geometric": Calibration, "leg_scale": Calibration, "supported":
    "geometric" | "leg scale", "cv_rms_m": {...}, "measure": what was compared, "unit": "m"
    or "sd" (output-error poses with a pose noise: in standard deviations), "verdict": one
    line}`; `kwargs` go to `calibrate` (method joint, the default, or output-error).

    Conventions:
        - Frame: As `calibrate`: {B} and {P}.
        - Units: Metres (`cv_rms_m`).
        - Shape: Scalars per model, `Calibration`s as `calibrate`'s.
        - Paper: Eq. (2) with and without the reading scale `s_i` (`l_i0 + Δl_i` vs `(1 + s_i) l_i0
          + Δl_i`).
    """
    kwargs = {k: v for k, v in kwargs.items() if k not in ("leg_scale", "folds")}
    method = kwargs.get("method", "joint")
    if method not in ("joint", "output-error"):
        raise ValueError("comparing models needs the joint or output-error method (the "
                         "per-leg method cannot identify the reading scale)")  # fmt: skip
    cals = {
        name: calibrate(nominal, measurements, leg_scale=scale, folds=folds, **kwargs)
        for name, scale in (("geometric", False), ("leg_scale", True))
    }
    key = "weighted_rms" if method == "output-error" else "rms_m"
    cv = {k: c.cross_validation.get(key) for k, c in cals.items()}
    if cv["geometric"] is None or cv["leg_scale"] is None:
        why = cals["leg_scale"].cross_validation.get("skipped") or cals[
            "geometric"].cross_validation.get("skipped")  # fmt: skip
        raise ValueError(f"cannot compare the models by cross-validation: {why}")
    supported, verdict = model_verdict(cv["geometric"], cv["leg_scale"])
    measure = ("RMS weighted error of held-out rows" if method == "output-error"
               else "RMS leg residual of held-out rows")  # fmt: skip
    # with a pose noise the output-error weights are 1/σ: the errors in standard deviations
    unit = "sd" if method == "output-error" and kwargs.get("pose_noise") is not None else "m"
    return {**cals, "supported": supported, "cv_rms_m": cv, "measure": measure, "unit": unit,
            "verdict": verdict}


def model_verdict(geometric: float, leg_scale: float) -> tuple[str, str]:
    """`(supported, verdict)` from the two models' cross-validated residuals: the leg-scale
    model when it is at least `SCALE_SUPPORT_GAIN` better (a residual of exactly zero, as
    noise-free data can give, included), else the geometric one."""
    gain = 1.0 - leg_scale / geometric if geometric > 0 else 0.0
    if gain >= SCALE_SUPPORT_GAIN:
        lower = (f"{geometric / leg_scale:.3g}x lower" if leg_scale > 0
                 else f"zero, against {geometric:.3g}")  # fmt: skip
        return "leg scale", ("the data support the leg-scale model: its cross-validated "
                             f"residual is {lower}")  # fmt: skip
    return "geometric", (f"the data support the geometric model: the leg scale changes the "
                         f"cross-validated residual by {-100 * gain:+.1f} % (less than "
                         f"{100 * SCALE_SUPPORT_GAIN:.0f} % better)")  # fmt: skip
