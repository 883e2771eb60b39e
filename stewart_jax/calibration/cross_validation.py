"""k-fold cross-validation of a calibration: the leg residual of held-out rows
(`calibrate(folds=k)`), the measure `compare_models` uses."""

import functools

import jax
import numpy as np

from ..campaign.measurement import (
    MIN_CONFIGURATIONS,
    MIN_JOINT_CONFIGURATIONS,
    MIN_SCALE_CONFIGURATIONS,
    Measurements,
    take_rows,
)
from ..model.geometry import Geometry, from_joint_parameters, joint_parameters, leg_parameters
from ..numerics.batching import pad_rows, padded_size
from ..numerics.cache import ONE_SHOT
from ..numerics.store import stored_jit
from .joint import identify_joint
from .kernel import leg_residuals_m
from .per_leg import group_by_leg, group_rows, identify_legs


@functools.partial(stored_jit, static_argnames=("loss", "max_iterations"),
                   compiler_options=ONE_SHOT)  # fmt: skip
def _per_leg_solves(starts, masks, rot, trans, fixed, f_scale, loss, max_iterations):
    """The per-leg solve from each start `(k, 6, 6)` with each row mask `(k, 6, M)` (the
    folds of a cross-validation)."""

    def solve(x0, mask):
        return identify_legs(x0, rot, trans, mask, fixed, max_iterations, loss=loss,
                             f_scale_m=f_scale)  # fmt: skip

    return jax.vmap(solve)(starts, masks)


@functools.partial(stored_jit, static_argnames=("loss", "max_iterations"),
                   compiler_options=ONE_SHOT)  # fmt: skip
def _joint_solves(starts, masks, rot, trans, cmds, noise, f_scale, loss, max_iterations):
    """The joint solve from each start `(k, 6, n)` with each row mask `(k, N)` (the folds of
    a cross-validation)."""

    def solve(x0, mask):
        return identify_joint(x0, rot, trans, cmds, mask, noise, max_iterations, loss=loss,
                              f_scale_m=f_scale)  # fmt: skip

    return jax.vmap(solve)(starts, masks)


def deal_folds(used: np.ndarray, folds: int) -> np.ndarray:
    """`(N,)` each row's fold: the `used` rows dealt to `folds` folds in turn (the j-th used
    row to fold j mod k), -1 for a row not used."""
    fold_of = np.full(len(used), -1)
    fold_of[np.flatnonzero(used)] = np.arange(int(np.sum(used))) % folds
    return fold_of


def cross_validate(
    geometry: Geometry,
    measurements: Measurements,
    used: np.ndarray,
    folds: int,
    *,
    method: str = "joint",
    pose_noise=None,
    max_iterations: int = 100,
    leg_scale: bool = False,
    loss: str = "linear",
    f_scale_m=None,
) -> dict:
    """k-fold cross-validated RMS leg residual of a calibration: the `used` rows are dealt
    to `folds` folds in turn; each fold's rows are predicted by the model fitted (from
    `geometry`) on the other folds' rows, and every leg residual of every held-out row
    (`leg_residuals_m`, metres) enters the RMS. Returns `{"folds", "rms_m",
    "per_leg_rms_m", "converged_folds"}`, or `{"folds", "skipped": why}` when a fold's
    training rows are too few for the model."""
    fold_of = deal_folds(used, folds)
    train = np.stack([(fold_of >= 0) & (fold_of != k) for k in range(folds)])  # (k, N)
    f = 1.0 if f_scale_m is None else np.asarray(f_scale_m, np.float64)
    fixed = np.asarray(measurements.fixed_leg)
    if method == "per-leg":
        rows = group_rows(fixed)  # (6, M)
        masks = np.where(rows[None] >= 0, train[:, np.maximum(rows, 0)], False)
        low = masks.sum(axis=-1).min()
        if low < MIN_CONFIGURATIONS:
            return {"folds": folds, "skipped": f"a fold leaves a leg group {low} rows "
                    f"(at least {MIN_CONFIGURATIONS} needed)"}  # fmt: skip
        rot, trans, _, fixed_cmd = group_by_leg(measurements)
        # the groups padded to their bucket (copies of a group's first row, mask 0)
        size = padded_size(rot.shape[1])
        rot, trans, fixed_cmd = (np.swapaxes(pad_rows(np.swapaxes(a, 0, 1), size), 0, 1)
                                 for a in (rot, trans, fixed_cmd))  # fmt: skip
        masks = np.pad(masks, ((0, 0), (0, 0), (0, size - masks.shape[-1])))
        x0 = np.asarray(leg_parameters(geometry))
        x, offsets, diag = _per_leg_solves(np.broadcast_to(x0, (folds,) + x0.shape),
                                           masks.astype(np.float64), rot, trans, fixed_cmd, f,
                                           loss, max_iterations)  # fmt: skip
        x = np.concatenate([np.asarray(x), np.asarray(offsets)[..., None]], axis=-1)
    else:
        need = MIN_SCALE_CONFIGURATIONS if leg_scale else MIN_JOINT_CONFIGURATIONS
        low = int(train.sum(axis=1).min())
        if low < need:
            return {"folds": folds, "skipped": f"a fold leaves {low} training rows "
                    f"(at least {need} needed)"}  # fmt: skip
        x0 = np.asarray(joint_parameters(geometry, leg_scale))
        noise = None if pose_noise is None else np.asarray(pose_noise, np.float64)
        size = padded_size(len(fold_of))  # the rows padded to their bucket (mask 0)
        rows = pad_rows(tuple(np.asarray(a, np.float64) for a in (
            measurements.rotation, measurements.translation, measurements.commands)), size)
        masks = np.pad(train, ((0, 0), (0, size - len(fold_of)))).astype(np.float64)
        x, diag = _joint_solves(np.broadcast_to(x0, (folds,) + x0.shape), masks, *rows, noise,
                                f, loss, max_iterations)[:2]  # fmt: skip
        x = np.asarray(x)
    held = []
    for k in range(folds):
        rows_k = np.flatnonzero(fold_of == k)
        held.append(leg_residuals_m(from_joint_parameters(x[k]), take_rows(measurements, rows_k)))
    converged = np.all(np.asarray(diag.converged), axis=-1)
    fold_rms = [float(np.sqrt(np.mean(h**2))) for h in held]
    held = np.concatenate(held)
    return {
        "folds": folds,
        "rms_m": float(np.sqrt(np.mean(held**2))),
        "per_leg_rms_m": np.sqrt(np.mean(held**2, axis=0)).tolist(),
        "converged_folds": int(converged.sum()),
        "failed_folds": [k + 1 for k in range(folds) if not converged[k]],
        "fold_rms_m": fold_rms,
    }
