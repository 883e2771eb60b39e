"""Measurements and the simulated fixed-leg campaign (section 3.1, Fig. 2, Table II).

A measured configuration is a row: the leg held fixed for its group, the six transducer
readings `l_i0` (metres) and the measured plate pose (R, t) in {B}. The paper's procedure
holds leg i at one length while the other five move, and measures the pose; at least seven
configurations per leg (Lemma 1), about twice that against noise.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import Array

from .geometry import Geometry, as_float64
from .kinematics import WorkingMode, forward_kinematics
from .rotations import so3_exp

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
    """

    fixed_leg: Array
    commands: Array
    rotation: Array
    translation: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SimulatedCampaign:
    """Output of `simulate_measurements`.

    Attributes:
        measurements: the noisy measured configurations, `6 * configurations` rows grouped
            by fixed leg 1..6.
        true_rotation, true_translation: `(m, 3, 3)`, `(m, 3)` the noise-free poses.
        reachable: `(6,)` how many of each leg's candidate command sets had a valid FK
            solution.
        complete: `(6,)` bool, whether each leg got all its configurations; where False,
            that leg's missing rows have NaN poses.
    """

    measurements: Measurements
    true_rotation: Array
    true_translation: Array
    reachable: Array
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


def add_pose_noise(
    key: Array, rotation: Array, translation: Array, rotation_rad: float, position_m: float
) -> tuple[Array, Array]:
    """Table II measurement noise on one pose: `exp(w) R`, `t + e` with `w`, `e` uniform
    in `[-rotation_rad, rotation_rad]^3`, `[-position_m, position_m]^3`."""
    kw, ke = jax.random.split(key)
    w = jax.random.uniform(kw, (3,), minval=-1.0, maxval=1.0) * rotation_rad
    e = jax.random.uniform(ke, (3,), minval=-1.0, maxval=1.0) * position_m
    return so3_exp(w) @ rotation, translation + e


def _draw_reachable(key, geometry, fixed_leg, fixed_length, span, n, candidates, mode):
    """`n` command sets with valid FK, drawn uniformly in `span` with leg `fixed_leg`
    (0-based; -1 for none) held at `fixed_length`; first `n` valid of `candidates` draws."""
    cmds = jax.random.uniform(key, (candidates, 6), minval=span[0], maxval=span[1])
    cmds = jnp.where(jnp.arange(6) == fixed_leg, fixed_length, cmds)
    fk = forward_kinematics(geometry, cmds, mode=mode)
    order = jnp.argsort(~fk.valid, stable=True)[:n]
    return cmds[order], fk.rotation[order], fk.translation[order], jnp.sum(fk.valid)


@functools.partial(jax.jit, static_argnames=("n", "span", "candidates", "mode"))
def sample_commands(
    key: Array,
    geometry: Geometry,
    n: int,
    *,
    span: tuple[float, float] = PAPER_SPAN_M,
    candidates: int | None = None,
    mode: WorkingMode = WorkingMode(),
) -> tuple[Array, Array, Array, Array]:
    """`n` leg-command sets, uniform in `span` (metres), that `geometry` can reach.

    Returns `(commands (n, 6), rotation (n, 3, 3), translation (n, 3), reachable)`:
    the poses are FK under `geometry`; `reachable` counts valid draws among `candidates`
    (default `16 n`); if it is below `n` the missing rows are NaN poses.
    """
    candidates = candidates or 16 * n
    return _draw_reachable(key, geometry, -1, 0.0, span, n, candidates, mode)


@functools.partial(jax.jit, static_argnames=("configurations", "span", "candidates", "mode"))
def _simulate(key, geometry, noise, fixed_lengths, configurations, span, candidates, mode):
    k_draw, k_noise = jax.random.split(key)
    legs = jnp.arange(6)
    draw = jax.vmap(
        lambda k, leg, length: _draw_reachable(
            k, geometry, leg, length, span, configurations, candidates, mode
        )
    )
    cmds, rot, trans, reachable = draw(jax.random.split(k_draw, 6), legs, fixed_lengths)
    m = 6 * configurations
    cmds, rot, trans = cmds.reshape(m, 6), rot.reshape(m, 3, 3), trans.reshape(m, 3)
    noisy_r, noisy_t = jax.vmap(lambda k, r, t: add_pose_noise(k, r, t, noise[0], noise[1]))(
        jax.random.split(k_noise, m), rot, trans
    )
    fixed_leg = jnp.repeat(legs + 1, configurations)
    return SimulatedCampaign(
        measurements=Measurements(fixed_leg, cmds, noisy_r, noisy_t),
        true_rotation=rot,
        true_translation=trans,
        reachable=reachable,
        complete=reachable >= configurations,
    )


def simulate_measurements(
    key: Array,
    geometry: Geometry,
    *,
    configurations: int = 18,
    noise: str | tuple[float, float] = "none",
    fixed_lengths: float | Array = PAPER_FIXED_LENGTH_M,
    span: tuple[float, float] = PAPER_SPAN_M,
    candidates: int | None = None,
    mode: WorkingMode = WorkingMode(),
) -> SimulatedCampaign:
    """Simulate the fixed-leg measurement campaign of Fig. 2 on the platform `geometry`.

    For each leg i: hold its command at `fixed_lengths[i]` (paper: leg 1 at 1 m), draw the
    other five uniformly in `span` (paper: 1.2 +- 0.125 m), solve FK under `geometry` and
    keep the first `configurations` draws with a valid solution (out of `candidates`,
    default 64 per configuration: only about one draw in seven is reachable in the paper's
    setup), then add Table II noise `noise` to the poses.

    Args:
        key: PRNG key.
        geometry: the platform measured (the "true" geometry).
        configurations: configurations per leg, m.
        noise: a Table II type ("none", "I".."V") or `(rotation_rad, position_m)`.
        fixed_lengths: scalar or `(6,)` fixed commands, metres.
        span: `(low, high)` for the moving legs, metres.
        candidates: random draws per leg.
        mode: the working mode a pose must be in.
    Returns:
        `SimulatedCampaign`; check `complete` before using the data.
    """
    rot_w, pos_w = noise_half_widths(noise)
    fixed = jnp.broadcast_to(jnp.asarray(fixed_lengths, jnp.float64), (6,))
    span = (float(span[0]), float(span[1]))
    candidates = candidates or 64 * configurations
    return _simulate(
        key,
        as_float64(geometry),
        jnp.array([rot_w, pos_w]),
        fixed,
        configurations,
        span,
        candidates,
        mode,
    )
