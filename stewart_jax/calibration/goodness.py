"""Goodness of fit: does a fit explain its data within the stated noise?

With the instrument's noise stated, the whitened residuals of a fit that explains its data
have `χ² = Σ r²` near its degrees of freedom (the residual numbers used minus the identified
rank). The test is two-sided at `P_LIMIT`: a χ² far above says the model does not explain the
data (a moved instrument, a missing session column, outliers, wrong units, a wrong noise
figure); far below, that the stated noise is larger than the data show. The Birge ratio
`S = √(χ²/dof)` then scales the covariance, the standard deviations and the predicted errors
by `max(1, S)` (as the Particle Data Group does), with no jump at a threshold; where the test
fails the prediction is also marked unreliable. Scaling fixes an understated noise, not a
wrong model.

Uniform (bounded) noise, as Table II's, has a lighter tail than the Gaussian the χ²
distribution assumes: the test is then conservative (fewer false alarms than its level), not
liberal."""

import math

P_LIMIT = 1e-3


def _gamma_p_q(a: float, x: float) -> tuple[float, float]:
    """The regularised incomplete gamma functions `(P(a, x), Q(a, x))`: the series below
    `a + 1`, Lentz's continued fraction above (float64, relative error ~1e-14)."""
    if x <= 0.0:
        return 0.0, 1.0
    log_front = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        k = a
        for _ in range(10000):
            k += 1.0
            term *= x / k
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        p = min(1.0, total * math.exp(log_front))
        return p, 1.0 - p
    tiny = 1e-300
    b = x + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    for i in range(1, 10000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        step = d * c
        h *= step
        if abs(step - 1.0) < 1e-16:
            break
    q = min(1.0, math.exp(log_front) * h)
    return 1.0 - q, q


def chi_square_p_values(chi2: float, dof: int) -> tuple[float, float]:
    """`(P(X >= chi2), P(X <= chi2))` for X ~ χ²(dof) (no compiled code: numpy and math)."""
    p, q = _gamma_p_q(0.5 * max(dof, 1), 0.5 * max(chi2, 0.0))
    return q, p


def goodness_of_fit(chi2: float, dof: int, what: str, noise_known: bool = True) -> dict:
    """The JSON block of a fit's χ² test (`what`: "pose", "point", "distance"): `{"noise":
    "stated" | "estimated", "chi_square", "dof", "reduced_chi_square", "birge_ratio",
    "p_value", "passed", "too_small", "scaled_by", "reliable"}`. Without a stated noise only
    the dof is given and nothing is tested (the fit's own residual scale is its noise)."""
    dof = int(max(dof, 1))
    if not noise_known:
        return {"noise": "estimated", "what": what, "dof": dof, "tested": False,
                "scaled_by": 1.0, "reliable": True}  # fmt: skip
    chi2 = float(chi2)
    upper, lower = chi_square_p_values(chi2, dof)
    s = math.sqrt(chi2 / dof)
    return {
        "noise": "stated", "tested": True, "what": what, "chi_square": chi2, "dof": dof,
        "reduced_chi_square": chi2 / dof, "birge_ratio": s, "p_value": upper,
        "p_value_low": lower, "passed": bool(upper >= P_LIMIT),
        "too_small": bool(lower < P_LIMIT), "scaled_by": max(1.0, s),
        "reliable": bool(upper >= P_LIMIT),
    }  # fmt: skip


def goodness_lines(g: dict) -> tuple[list[str], list[str]]:
    """`(summary lines, warning lines)` of a χ² block."""
    if not g.get("tested"):
        flag = {"point": "--point-noise", "distance": "--distance-noise"}.get(
            g.get("what"), "--pose-noise")  # fmt: skip
        return [f"goodness of fit: no stated noise, so no chi2 test (the fit's own residual "
                f"scale is its noise; {g['dof']} degrees of freedom); state it with "
                f"{flag}"], []  # fmt: skip
    line = (f"goodness of fit: chi2 {g['chi_square']:.4g} on {g['dof']} degrees of freedom "
            f"(chi2/dof {g['reduced_chi_square']:.3g}, p = {g['p_value']:.2g}) under the "
            f"stated {g['what']} noise")  # fmt: skip
    warnings = []
    if not g["passed"]:
        warnings.append(
            f"the model does not explain the data: residuals {g['birge_ratio']:.3g}x the "
            f"stated {g['what']} noise (chi2 {g['chi_square']:.3g} on {g['dof']} degrees of "
            f"freedom, p = {g['p_value']:.1e}); likely causes: a moved instrument (a missing "
            "session column: --sessions auto), outliers, wrong units (--units), a wrong noise "
            f"figure. The standard deviations and predicted errors are scaled by "
            f"{g['scaled_by']:.3g} and marked unreliable"
        )
    elif g["scaled_by"] > 1.0:
        line += (f"; the standard deviations and predicted errors are scaled by the Birge "
                 f"ratio {g['scaled_by']:.4g}")  # fmt: skip
    if g["too_small"]:
        warnings.append(
            f"the stated {g['what']} noise is larger than the data show: chi2/dof "
            f"{g['reduced_chi_square']:.3g} (p = {g['p_value_low']:.1e} that it is this "
            "small); the standard deviations and predicted errors are then conservative"
        )
    return [line], warnings


def scale_prediction(predicted: dict, factor: float, reliable: bool) -> dict:
    """A predicted-error block with every error scaled by `factor`, and `"scaled_by"`,
    `"reliable"` beside them."""
    out = {k: (v * factor if isinstance(v, float) and k not in ("rows", "poses") else v)
           for k, v in predicted.items()}  # fmt: skip
    out["scaled_by"], out["reliable"] = float(factor), bool(reliable)
    return out
