"""Measurements: the data model of a campaign (section 3.1, Fig. 2, Table II).

A measured configuration is a row: the leg held fixed for its group, the six transducer
readings `l_i0` (metres) and the measured plate pose (R, t) in {B}. The paper's procedure
holds leg i at one length while the other five move, and measures the pose; at least seven
configurations per leg (Lemma 1), about twice that against noise. Beyond the paper: target
points of a tracker (`PointMeasurements`) and distances of a ball bar
(`DistanceMeasurements`), and Table II's noise types."""

import dataclasses

import jax
import numpy as np
from jax import Array

# Table II, as (orientation half-width in rad, position half-width in m). The table's
# position column is labelled mm and is read literally: type III is U[-0.002, 0.002] mm,
# i.e. +-2 micrometres, and types IV and V are +-20 micrometres. Orientation noise is a
# rotation vector with U[-a, a] components applied in {B}: R_measured = exp(w) R.
NOISE_TYPES: dict[str, tuple[float, float]] = {
    "none": (0.0, 0.0),
    "I": (2e-5, 0.0),
    "II": (2e-4, 0.0),
    "III": (0.0, 2e-6),
    "IV": (0.0, 2e-5),
    "V": (2e-4, 2e-5),
}
"""Table II's measurement noise types: name -> `(rotation_rad, position_m)`, the half-widths of
uniform noise `U[-a, a]` on each rotation-vector and position component.

Conventions:
    - Frame: Orientation noise is a rotation vector applied in {B} (`R_measured = exp(w) R`);
      position noise is added to t in {B}.
    - Units: `(orientation half-width rad, position half-width m)`; the table's position column
      (labelled mm) is read literally: type III is ±2 µm, IV and V ±20 µm.
    - Shape: Name -> `(2,)` tuple; keys "none", "I".."V".
    - Paper: Table II (section 4.2).
"""

# What an identification needs of a data set (checked by the loaders and by `calibrate`).
MIN_CONFIGURATIONS = 7  # per-leg method: rows a fixed-leg group (Lemma 1, corollary)
MIN_JOINT_CONFIGURATIONS = 8  # joint method: 7 parameters a leg, one more row
MIN_SCALE_CONFIGURATIONS = 9  # joint method with the reading scale: 8 parameters a leg

PAPER_SPAN_M = (1.2 - 0.125, 1.2 + 0.125)
PAPER_FIXED_LENGTH_M = 1.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Measurements:
    """Measured configurations, one per row (a frozen pytree).

    Attributes:
        fixed_leg: `(m,)` int, the leg (1-6) held fixed in the row's group.
        commands: `(m, 6)` transducer readings `l_i0`, metres.
        rotation: `(m, 3, 3)` measured R ({P} -> {B}).
        translation: `(m, 3)` measured plate origin t in {B}, metres.

    Conventions:
        - Frame: R maps {P} to {B} (or to a frame {W} that `calibrate`'s `world_to_base` or
          `world_frame` maps into {B}); t in that frame.
        - Units: Metres; unit rotation matrices.
        - Shape: `fixed_leg (m,)`, `commands (m, 6)`, `rotation (m, 3, 3)`, `translation (m, 3)`.
        - Paper: The measurement procedure of section 3.1 (Fig. 2), one row per configuration j.
    """

    fixed_leg: Array
    commands: Array
    rotation: Array
    translation: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PointMeasurements:
    """Partial measurements: target points, one or more a row (a laser tracker's reflectors
    on the plate), for the output-error method; no pose is fitted.

    Attributes:
        fixed_leg: `(m,)` int, 1-6 for a fixed-leg group, 0 for a free configuration.
        commands: `(m, 6)` transducer readings `l_i0`, metres.
        points: `(m, K, 3)` measured target positions, metres, in {B} (or in a tracker
            frame {W}: `calibrate(..., world_to_base=...)` maps them, `world_frame=True`
            estimates the transform).

    Conventions:
        - Frame: Points in {B}, or in the tracker frame {W}; targets (given to `calibrate`) in {P}.
        - Units: Metres.
        - Shape: `fixed_leg (m,)`, `commands (m, 6)`, `points (m, K, 3)`.
        - Paper: Eq. (2) gives the pose behind each row; point measurement is beyond the paper.
    """

    fixed_leg: Array
    commands: Array
    points: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DistanceMeasurements:
    """Partial measurements: one distance a row, between a fixed pivot and a tool point on
    the plate (a ball bar, a wire potentiometer or an interferometer), for the output-error
    method.

    Attributes:
        fixed_leg: `(m,)` int, 1-6 for a fixed-leg group, 0 for a free configuration.
        commands: `(m, 6)` transducer readings `l_i0`, metres.
        distances: `(m,)` measured pivot-to-tool distances, metres.

    Conventions:
        - Frame: Readings have none; the distance is between the pivot in {B} and the tool point in
          {P}.
        - Units: Metres.
        - Shape: `fixed_leg (m,)`, `commands (m, 6)`, `distances (m,)`.
        - Paper: Eq. (2) gives the pose behind each reading; output-error measurement is beyond the
          paper.
    """

    fixed_leg: Array
    commands: Array
    distances: Array


def take_rows(measurements, rows: np.ndarray):
    """The rows `rows` (indices or an `(N,)` bool mask) of any measurements (every field
    rows first), as numpy arrays."""
    return jax.tree.map(lambda a: np.asarray(a)[rows], measurements)


@dataclasses.dataclass(frozen=True)
class DistanceSetup:
    """Where a distance instrument is: its fixed `pivot (3,)` in {B} and its `tool (3,)`
    point in {P}, metres (a ball bar's two ball centres). `measured_distances` gives what it
    reads.

    Conventions:
        - Frame: `pivot` in {B}, `tool` in {P}.
        - Units: Metres.
        - Shape: `pivot (3,)`, `tool (3,)`.
        - Paper: Not in the paper (an output-error instrument).
    """

    pivot: np.ndarray
    tool: np.ndarray


def measured_distances(setup: DistanceSetup, rotation: Array, translation: Array) -> np.ndarray:
    """`(m,)` pivot-to-tool distances `||c - (R_j u + t_j)||` of poses `(m, 3, 3)`, `(m, 3)`
    in {B} (numpy)."""
    tool = np.einsum("nij,j->ni", np.asarray(rotation), np.asarray(setup.tool))
    return np.linalg.norm(np.asarray(setup.pivot) - tool - np.asarray(translation), axis=-1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SimulatedCampaign:
    """Output of `simulate_measurements`.

    Attributes:
        measurements: the noisy measured configurations, `6 * configurations` rows grouped
            by fixed leg 1..6.
        true_rotation, true_translation: `(m, 3, 3)`, `(m, 3)` the noise-free poses.
        reachable: `(6,)` reachable command sets kept per leg (at most `configurations`).
        drawn: `(6,)` random command sets each leg's stream took: up to its last kept one,
            or every draw allowed when it found too few.
        complete: `(6,)` bool, whether each leg got all its configurations; where False,
            that leg's missing rows have NaN poses.

    Conventions:
        - Frame: Poses: R maps {P} to {B}, t in {B}.
        - Units: Metres.
        - Shape: `true_rotation (m, 3, 3)`, `true_translation (m, 3)`, `reachable`, `drawn`,
          `complete (6,)` (`(1,)` for free poses).
        - Paper: Section 4.2's simulated measurements with Table II noise.
    """

    measurements: Measurements
    true_rotation: Array
    true_translation: Array
    reachable: Array
    drawn: Array
    complete: Array


def noise_half_widths(noise: str | tuple[float, float]) -> tuple[float, float]:
    """`(orientation rad, position m)` half-widths for a Table II type name or a pair."""
    if isinstance(noise, str):
        try:
            return NOISE_TYPES[noise]
        except KeyError:
            raise ValueError(
                f"unknown noise type {noise!r}; expected one of {', '.join(NOISE_TYPES)}"
            ) from None
    rot, pos = noise
    return float(rot), float(pos)
