"""`compare_models`: does the data support the reading-scale model? Both models are fitted
and cross-validated; the scale model must lower the held-out leg residual by
`SCALE_SUPPORT_GAIN` to be preferred."""



from ..campaign.measurement import Measurements
from ..model.geometry import Geometry
from .front import calibrate

SCALE_SUPPORT_GAIN = 0.05  # the scale model must lower the CV residual by 5 % to be preferred


def compare_models(
    nominal: Geometry | None, measurements: Measurements, *, folds: int = 5, **kwargs
) -> dict:
    """Calibrate with the geometric model (7 parameters a leg) and the reading-scale model
    (8), joint method, each with a `folds`-fold cross-validated RMS leg residual, and say
    which the data support: the scale model when it lowers the cross-validated residual by
    at least `SCALE_SUPPORT_GAIN` (5 %), else the geometric model (fewer parameters).

    Returns `{"geometric": Calibration, "leg_scale": Calibration, "supported":
    "geometric" | "leg scale", "cv_rms_m": {...}, "verdict": one line}`; `kwargs` go to
    `calibrate` (method must be joint).

    Conventions:
        - Frame: As `calibrate`: {B} and {P}.
        - Units: Metres (`cv_rms_m`).
        - Shape: Scalars per model, `Calibration`s as `calibrate`'s.
        - Paper: Eq. (2) with and without the reading scale `s_i` (`l_i0 + Δl_i` vs `(1 + s_i) l_i0
          + Δl_i`).
    """
    kwargs = {k: v for k, v in kwargs.items() if k not in ("leg_scale", "folds")}
    if kwargs.get("method", "joint") != "joint":
        raise ValueError("comparing models needs the joint method (the per-leg method "
                         "cannot identify the reading scale)")  # fmt: skip
    cals = {
        name: calibrate(nominal, measurements, leg_scale=scale, folds=folds, **kwargs)
        for name, scale in (("geometric", False), ("leg_scale", True))
    }
    cv = {k: c.cross_validation.get("rms_m") for k, c in cals.items()}
    if cv["geometric"] is None or cv["leg_scale"] is None:
        why = cals["leg_scale"].cross_validation.get("skipped") or cals[
            "geometric"].cross_validation.get("skipped")  # fmt: skip
        raise ValueError(f"cannot compare the models by cross-validation: {why}")
    gain = 1.0 - cv["leg_scale"] / cv["geometric"]
    supported = "leg scale" if gain >= SCALE_SUPPORT_GAIN else "geometric"
    if supported == "leg scale":
        verdict = (f"the data support the leg-scale model: its cross-validated residual is "
                   f"{cv['geometric'] / cv['leg_scale']:.3g}x lower")  # fmt: skip
    else:
        verdict = (f"the data support the geometric model: the leg scale changes the "
                   f"cross-validated residual by {-100 * gain:+.1f} % (less than "
                   f"{100 * SCALE_SUPPORT_GAIN:.0f} % better)")  # fmt: skip
    return {**cals, "supported": supported, "cv_rms_m": cv, "verdict": verdict}
