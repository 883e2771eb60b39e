"""Platform geometry: joint centres, leg-length offsets and reading scales (the kinematic
parameters).

A Stewart platform has, for each leg i = 1..6, a base joint centre `b_i` in the base frame
{B}, a plate joint centre `p_i` in the plate frame {P}, a transducer offset `Δl_i` and a
reading scale error `s_i` such that the actual leg length is `(1 + s_i) l_i0 + Δl_i` (Zhuang &
Roth 1993, eq. 2, with `s_i = 0`; the scale is beyond the paper: an encoder or lead-screw
reading is converted to length by a factor that is never exact). Lengths in metres, `s_i`
dimensionless.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Geometry:
    """Kinematic parameters of a Stewart platform (a frozen pytree).

    Attributes:
        base: `(6, 3)` base joint centres `b_i` in {B}, metres.
        plate: `(6, 3)` plate joint centres `p_i` in {P}, metres.
        offsets: `(6,)` leg-length offsets `Δl_i` (eq. 2), metres. Defaults to zeros.
        scale: `(6,)` reading scale errors `s_i`, dimensionless; the actual length is
            `(1 + s_i) l_i0 + Δl_i` for transducer reading `l_i0`. Defaults to zeros (the
            paper's model `l_i0 + Δl_i`).

    Conventions:
        - Frame: `base` in {B}; `plate` in {P}.
        - Units: Metres; `scale` dimensionless.
        - Shape: `base (6, 3)`, `plate (6, 3)`, `offsets (6,)`, `scale (6,)`; batched geometries add
          leading dims to every field.
        - Paper: Eq. (1)-(2); the reading scale `s_i` is beyond the paper.
    """

    base: Array
    plate: Array
    offsets: Array = dataclasses.field(default_factory=lambda: np.zeros(6))
    scale: Array = dataclasses.field(default_factory=lambda: np.zeros(6))


# Semiregular base hexagon: pairs of joints 40 degrees apart, centred on 90, 210 and 330 deg.
BASE_ANGLES_DEG = (70.0, 110.0, 190.0, 230.0, 310.0, 350.0)
# Plate hexagon: joints 60 degrees apart (the regular case of a semiregular hexagon); each
# plate joint is the one nearest in angle to its leg's base joint.
PLATE_ANGLES_DEG = (60.0, 120.0, 180.0, 240.0, 300.0, 0.0)
BASE_RADIUS_M = 1.0
PLATE_RADIUS_M = 0.6


def _ring(radius: float, angles_deg) -> np.ndarray:
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], axis=-1)


def zhuang_roth_1993() -> Geometry:
    """Nominal geometry of the paper's simulation study (section 4.2, Fig. 3, Table I).

    Base: radius 1.0 m, joints at 70, 110, 190, 230, 310, 350 degrees. Plate: radius 0.6 m,
    joints at 60, 120, 180, 240, 300, 0 degrees. Both planar (z = 0), offsets zero. Leg 1 is
    Table I's nominal leg: b1 = (0.3420, 0.9397, 0), p1 = (0.3000, 0.5196, 0) to 4 decimals.

    Conventions:
        - Frame: `base` in {B}, `plate` in {P}.
        - Units: Metres.
        - Shape: A `Geometry`: `base (6, 3)`, `plate (6, 3)`, `offsets (6,)`.
        - Paper: Section 4.2, Fig. 3, Table I.
    """
    # placed on the device from numpy: eager `jnp` would compile a program for each
    return Geometry(
        base=jax.device_put(_ring(BASE_RADIUS_M, BASE_ANGLES_DEG)),
        plate=jax.device_put(_ring(PLATE_RADIUS_M, PLATE_ANGLES_DEG)),
        offsets=jax.device_put(np.zeros(6)),
        scale=jax.device_put(np.zeros(6)),
    )


def actual_lengths(geometry: Geometry, readings: Array) -> Array:
    """Actual leg lengths `(1 + s_i) l_i0 + Δl_i` `(..., 6)` of transducer readings
    `l_i0 (..., 6)`, metres."""
    return (1.0 + geometry.scale) * readings + geometry.offsets


def readings_of(geometry: Geometry, lengths: Array) -> Array:
    """Transducer readings `(L_i - Δl_i) / (1 + s_i)` `(..., 6)` that give actual leg lengths
    `L_i (..., 6)`, metres (the inverse of `actual_lengths`)."""
    return (lengths - geometry.offsets) / (1.0 + geometry.scale)


def table1_leg1() -> dict[str, np.ndarray]:
    """Table I of the paper: leg 1's nominal and "actual" parameters, metres.

    Returns `{"nominal": (6,), "actual": (6,)}` ordered `(b_x, b_y, b_z, p_x, p_y, p_z)`.

    Conventions:
        - Frame: `b` in {B}, `p` in {P}.
        - Units: Metres.
        - Shape: `{"nominal": (6,), "actual": (6,)}`.
        - Paper: Table I.
    """
    return {
        "nominal": np.array([0.3420, 0.9397, 0.0000, 0.3000, 0.5196, 0.0000]),
        "actual": np.array([0.3171, 0.9451, -0.0154, 0.2925, 0.5392, 0.0163]),
    }


def plate_rms_radius(geometry: Geometry) -> float:
    """RMS distance of the plate joints from their centroid, metres."""
    plate = np.asarray(geometry.plate, np.float64)
    return float(np.sqrt(np.mean(np.sum((plate - plate.mean(0)) ** 2, -1))))


def perturb_geometry(
    key: Array,
    geometry: Geometry,
    half_width_m: float = 0.03,
    offset_half_width_m: float = 0.0,
    scale_half_width: float = 0.0,
) -> Geometry:
    """A "true" geometry: `geometry` plus uniform errors (section 4.2's simulated platform).

    Every coordinate of `base` and `plate` moves by U[-half_width_m, half_width_m]; every
    offset by U[-offset_half_width_m, offset_half_width_m] (metres); every reading scale by
    U[-scale_half_width, scale_half_width] (dimensionless; drawn from its own stream, so
    adding it leaves the joints and offsets of a key unchanged). The paper's "5%" errors are
    read as 5% of the plate radius 0.6 m, i.e. the default 0.03 m, which covers Table I.

    Conventions:
        - Frame: As `geometry`: `base` in {B}, `plate` in {P}.
        - Units: Metres; scale dimensionless.
        - Shape: The geometry's shapes (`(6, 3)`, `(6,)`).
        - Paper: Section 4.2's simulated true platform (Table I).
    """
    kb, kp, ko = jax.random.split(key, 3)
    base = jnp.asarray(geometry.base)
    plate = jnp.asarray(geometry.plate)
    offsets = jnp.asarray(geometry.offsets)
    scale = jnp.asarray(geometry.scale)
    ks = jax.random.fold_in(key, 4)
    return Geometry(
        base=base + jax.random.uniform(kb, base.shape, minval=-half_width_m, maxval=half_width_m),
        plate=plate
        + jax.random.uniform(kp, plate.shape, minval=-half_width_m, maxval=half_width_m),
        offsets=offsets
        + jax.random.uniform(
            ko, offsets.shape, minval=-offset_half_width_m, maxval=offset_half_width_m
        ),
        scale=scale
        + jax.random.uniform(ks, scale.shape, minval=-scale_half_width, maxval=scale_half_width),
    )


def as_float64(geometry: Geometry) -> Geometry:
    """`geometry` with float64 arrays, after checking the shapes: base and plate `(6, 3)`,
    offsets and scale `(6,)`. Raises `ValueError` (at trace time under jit) on a wrong shape. A
    geometry of plain numbers stays numpy (no JAX dispatch at the input boundary)."""
    xp = jnp if any(isinstance(a, jax.Array) for a in jax.tree.leaves(geometry)) else np
    base = xp.asarray(geometry.base, xp.float64)
    plate = xp.asarray(geometry.plate, xp.float64)
    offsets = xp.asarray(geometry.offsets, xp.float64)
    scale = xp.asarray(geometry.scale, xp.float64)
    for name, arr, shape in (
        ("base", base, (6, 3)),
        ("plate", plate, (6, 3)),
        ("offsets", offsets, (6,)),
        ("scale", scale, (6,)),
    ):
        if arr.shape != shape:
            raise ValueError(f"Geometry.{name} must have shape {shape}, got {arr.shape}")
    return Geometry(base=base, plate=plate, offsets=offsets, scale=scale)


PARAMETER_NAMES = ("b_x", "b_y", "b_z", "p_x", "p_y", "p_z", "dl", "s")


def joint_parameters(geometry: Geometry, leg_scale: bool = False) -> Array:
    """`(6, 7)` per-leg vectors `[b_i, p_i, Δl_i]` of the joint problem, metres, or with
    `leg_scale` `(6, 8)` `[b_i, p_i, Δl_i, s_i]` (numpy for a numpy geometry, else JAX)."""
    g = as_float64(geometry)
    cols = [g.base, g.plate, g.offsets[:, None]] + ([g.scale[:, None]] if leg_scale else [])
    return _xp(g).concatenate(cols, axis=-1)


def from_joint_parameters(x: Array) -> Geometry:
    """The geometry of per-leg vectors `x (..., 6, 7) = [b_i, p_i, Δl_i]` or `x (..., 6, 8) =
    [b_i, p_i, Δl_i, s_i]` (`joint_parameters`); scale zero for 7 columns."""
    scale = x[..., 7] if x.shape[-1] == 8 else np.zeros(x.shape[:-1])
    return Geometry(base=x[..., :3], plate=x[..., 3:6], offsets=x[..., 6], scale=scale)


def leg_parameters(geometry: Geometry) -> Array:
    """`(6, 6)` per-leg parameter vectors `x_i = [b_i, p_i]` (section 3.2), metres (numpy
    for a numpy geometry, else JAX)."""
    g = as_float64(geometry)
    return _xp(g).concatenate([g.base, g.plate], axis=-1)


def _xp(geometry: Geometry):
    """numpy when every field is a numpy array (no JAX dispatch at the boundary)."""
    numpy = all(isinstance(a, np.ndarray) for a in jax.tree.leaves(geometry))
    return np if numpy else jnp
