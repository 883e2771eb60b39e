"""The row-order test (`row_order`) on held-back rows, for `verify`.

Nothing is fitted to held-back rows, but their instrument may have moved between their
calibration and them (which `verify`'s frame change handles) or during them (which it does
not). So the test's fitted directions are one frame change common to every row (the station
model's columns over all rows; a pivot for distances) and the scan asks whether the rows
from some row on need a frame of their own beyond it. The residuals are the rows' errors
under the calibrated geometry: full poses through the legs (`verdict.leg_linearisation`, to
first order, no FK), target points and distances from the geometry's FK at their readings.
Whitened by the instrument's stated noise where given, else by the rows' own RMS."""

import jax
import numpy as np

from ..campaign.measurement import DistanceMeasurements, PointMeasurements, measured_distances
from ..campaign.tracker import target_points
from ..model.geometry import as_float64
from ..model.kinematics import forward_kinematics
from .row_order import Linearised, distance_models, point_models, pose_models, test_row_order
from .verdict import _group_scale, leg_linearisation


def held_back_row_order(geometry, measurements, *, valid, noise=None, targets=None,
                        setup=None, world_to_base=None, segment=None) -> dict:  # fmt: skip
    """The row-order block of held-back `measurements` (in {B}, or points in {W} with
    `world_to_base`) under the calibrated `geometry`: `row_order.test_row_order`'s result,
    its `row_index` 0-based into the measurements. `valid (N,)`: the rows the geometry
    reaches; `noise`: `(σ_rot, σ_pos)` (poses) or `(None, σ)` stated, else None; `segment
    (N,)`: each row's session (scanned within each)."""
    g = jax.tree.map(lambda a: np.asarray(a, np.float64), as_float64(geometry))
    rows = np.flatnonzero(np.asarray(valid, bool))
    cmds = np.asarray(measurements.commands, np.float64)[rows]
    if isinstance(measurements, (PointMeasurements, DistanceMeasurements)):
        fk = forward_kinematics(g, cmds)
        r, t = np.asarray(fk.rotation), np.asarray(fk.translation)
    if isinstance(measurements, PointMeasurements):
        pts = np.asarray(measurements.points, np.float64)[rows]
        if world_to_base is not None:  # the measured points into {B}
            pts = pts @ world_to_base[0].T + world_to_base[1]
        e = (target_points(np.asarray(targets), r, t) - pts).reshape(len(rows), -1)
        models = point_models(r, pts, np.asarray(targets))
        common, centre = models["station"], t
        w = np.full(e.shape[1], 1 / noise[1]) if noise else _group_scale(e, [slice(None)])
    elif isinstance(measurements, DistanceMeasurements):
        e = (measured_distances(setup, r, t) - np.asarray(measurements.distances)[rows])[:, None]
        models = distance_models(r, t, np.asarray(setup.pivot), np.asarray(setup.tool))
        common, centre = models["pivot"], t
        w = np.full(1, 1 / noise[1]) if noise else _group_scale(e, [slice(None)])
    else:
        rot = np.asarray(measurements.rotation, np.float64)[rows]
        centre = np.asarray(measurements.translation, np.float64)[rows]
        e, _, _ = leg_linearisation(g, rot, centre, cmds, False)
        models = pose_models(rot, centre, 1.0)
        common = models["station"]
        w = (np.array([1 / noise[1]] * 3 + [1 / noise[0]] * 3) if noise else
             _group_scale(e, [slice(0, 3), slice(3, 6)]))  # fmt: skip
    ok = np.isfinite(e).all(1)
    rows, e, common, centre = rows[ok], e[ok], common[ok], centre[ok]
    models = {k: v[ok] * w[None, :, None] for k, v in models.items()}
    seg = np.zeros(len(rows), int) if segment is None else np.asarray(segment)[rows]
    lin = Linearised(residuals=e * w, jacobian=common * w[None, :, None], models=models,
                     rows=rows, segment=seg, centre=centre,
                     noise=None if noise is None else tuple(noise))  # fmt: skip
    return test_row_order(lin)
