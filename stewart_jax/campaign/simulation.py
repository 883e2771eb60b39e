"""Simulated campaigns (section 4.2): reachable leg commands, the fixed-leg campaign of the
paper (`simulate_measurements`), free poses (`simulate_free_poses`) and Table II's pose
noise (`add_pose_noise`)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..model.geometry import Geometry, as_float64
from ..model.kinematics import WorkingMode, forward_kinematics, home_pose, in_working_mode
from ..model.kinematics import inverse_kinematics as _inverse_kinematics
from ..model.rotations import so3_exp
from .measurement import (
    PAPER_FIXED_LENGTH_M,
    PAPER_SPAN_M,
    Measurements,
    SimulatedCampaign,
    noise_half_widths,
)


def add_pose_noise(
    key: Array, rotation: Array, translation: Array, rotation_rad: float, position_m: float
) -> tuple[Array, Array]:
    """Table II measurement noise on one pose: `exp(w) R`, `t + e` with `w`, `e` uniform
    in `[-rotation_rad, rotation_rad]^3`, `[-position_m, position_m]^3`.

    Conventions:
        - Frame: `w` applied in {B} (`exp(w) R`), `e` added to t in {B}.
        - Units: Radians, metres.
        - Shape: `rotation (..., 3, 3)`, `translation (..., 3)`.
        - Paper: Table II (section 4.2).
    """
    kw, ke = jax.random.split(key)
    w = jax.random.uniform(kw, (3,), minval=-1.0, maxval=1.0)
    e = jax.random.uniform(ke, (3,), minval=-1.0, maxval=1.0)
    return scaled_pose_noise(w, e, rotation, translation, rotation_rad, position_m)


def scaled_pose_noise(
    unit_w: Array,
    unit_e: Array,
    rotation: Array,
    translation: Array,
    rotation_rad: float,
    position_m: float,
) -> tuple[Array, Array]:
    """Table II noise from unit draws `unit_w`, `unit_e` in [-1, 1]^3 (one pose):
    `exp(rotation_rad w) R`, `t + position_m e`. Studies reuse one set of unit draws at
    several noise levels (common random numbers)."""
    return so3_exp(unit_w * rotation_rad) @ rotation, translation + unit_e * position_m


def measure_commands(
    key: Array, geometry: Geometry, commands: Array, noise_half_widths: tuple[float, float]
) -> tuple[Array, Array, Array]:
    """Measure planned leg commands `(n, 6)` on the platform `geometry`: FK poses with
    Table II-style uniform noise of half-widths `(rotation rad, position m)`. Returns
    `(rotation (n, 3, 3), translation (n, 3), reached (n,))`; rows the platform cannot reach
    have identity / zero poses and `reached` False. Pure and jit-friendly."""
    fk = forward_kinematics(geometry, commands)
    n = commands.shape[0]
    kw, ke = jax.random.split(key)
    w = jax.random.uniform(kw, (n, 3), minval=-1.0, maxval=1.0)
    e = jax.random.uniform(ke, (n, 3), minval=-1.0, maxval=1.0)
    rot = jnp.where(fk.valid[:, None, None], fk.rotation, jnp.eye(3))
    trans = jnp.where(fk.valid[:, None], fk.translation, 0.0)
    rot, trans = jax.vmap(lambda w, e, r, t: scaled_pose_noise(w, e, r, t, *noise_half_widths))(
        w, e, rot, trans
    )
    return rot, trans, fk.valid


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ReachableDraws:
    """Output of `sample_reachable`: per item, the first `need` reachable command sets of its
    own random stream, in draw order.

    Attributes:
        commands: `(G, capacity, 6)` leg commands, metres (rows past `found` are NaN).
        rotation: `(G, capacity, 3, 3)` FK poses under the item's geometry (NaN past `found`).
        translation: `(G, capacity, 3)` metres (NaN past `found`).
        found: `(G,)` reachable command sets kept (at most the item's `need`).
        drawn: `(G,)` the random command sets it took: up to the `need`-th reachable one, or
            `max_draws` when fewer were found (a function of the item's stream alone).

    Conventions:
        - Frame: Poses: R maps {P} to {B}, t in {B}.
        - Units: Metres.
        - Shape: `commands (G, capacity, 6)`, `rotation (G, capacity, 3, 3)`, `translation (G,
          capacity, 3)`, `found`, `drawn (G,)`.
        - Paper: The random configurations of section 4.2 (Fig. 2 procedure).
    """

    commands: Array
    rotation: Array
    translation: Array
    found: Array
    drawn: Array


@functools.partial(jax.jit, static_argnames=("capacity", "span", "max_draws", "slots"))
def sample_reachable(
    keys: Array,
    geometries: Geometry,
    geometry_index: Array,
    fixed_leg: Array,
    fixed_length: Array,
    need: Array,
    *,
    capacity: int,
    span: tuple[float, float],
    max_draws: int,
    slots: int,
    mode: WorkingMode,
) -> ReachableDraws:
    """Rejection sampling of reachable leg commands for many items at once.

    Item g draws command sets `c_gj = U(span)^6` from its own stream `fold_in(keys[g], j)`,
    j = 0, 1, ..., with leg `fixed_leg[g]` (0-based, -1 for none) held at `fixed_length[g]`,
    and keeps the first `need[g]` whose FK under `geometries[geometry_index[g]]` is valid,
    giving up after `max_draws`. The result for an item depends only on its key, its geometry
    and its settings, never on the other items: batching changes nothing.

    Why not `vmap` of a per-item loop: acceptance rates differ by 20x between legs and
    platforms (2-40 % in the paper's setup), and a vmapped loop runs every item as long as
    the slowest. Here each round hands out all its `slots` candidate draws to the
    unfinished items, in proportion to the draws each is expected to still need (what it
    misses over its acceptance so far), and solves them as one batch. A round costs its
    slots whether they are used or not, and a draw past an item's last kept one is wasted:
    a share that fills the round and never hands an item much more than it needs takes the
    fewest rounds (with 1.5x the expected need, a 64-trial batch of the study took 47 rounds
    where 24 do now, for the same kept draws; its items need 22 rounds' worth).

    Conventions:
        - Frame: Poses under the item's geometry in {B}.
        - Units: Metres.
        - Shape: `keys (G,)`, per-item settings `(G,)` -> `ReachableDraws` of `(G, capacity, ...)`.
        - Paper: The random configurations of section 4.2 (Fig. 2 procedure).
    """
    fixed_leg = jnp.asarray(fixed_leg)
    fixed_length = jnp.asarray(fixed_length, jnp.float64)
    geometry_index = jnp.asarray(geometry_index)
    n_items = fixed_leg.shape[0]
    need = jnp.minimum(jnp.asarray(need), capacity)
    legs = jnp.arange(6)

    def draw(key, j):
        return jax.random.uniform(jax.random.fold_in(key, j), (6,), minval=span[0], maxval=span[1])

    def body(state):
        found, drawn, last, cmds, rot, trans, rounds = state
        missing = need - found
        active = (missing > 0) & (drawn < max_draws)
        rate = (found + 1.0) / (drawn + 8.0)  # acceptance estimate, prior 1 in 8
        expected = jnp.where(active, missing / rate, 0.0)  # draws each still needs
        share = slots / jnp.maximum(jnp.sum(expected), 1.0)
        want = jnp.ceil(share * expected).astype(drawn.dtype)
        alloc = jnp.where(active, jnp.clip(want, 1, max_draws - drawn), 0)
        end = jnp.cumsum(alloc)
        start = end - alloc
        slot = jnp.arange(slots)
        item = jnp.minimum(jnp.searchsorted(end, slot, side="right"), n_items - 1)
        used = slot < end[-1]
        j = drawn[item] + slot - start[item]
        c = jax.vmap(draw)(keys[item], j)
        c = jnp.where(legs == fixed_leg[item][:, None], fixed_length[item][:, None], c)
        geo = jax.tree.map(lambda a: a[geometry_index[item]], geometries)
        fk = jax.vmap(lambda g, x: forward_kinematics(g, x, mode=mode))(geo, c)
        ok = fk.valid & used
        # rank of each valid draw within its item, in draw order (an item's slots are
        # contiguous and ordered), then its row in the item's buffer
        inclusive = jnp.cumsum(ok)
        first = jnp.minimum(start[item], slots - 1)
        rank = inclusive - (inclusive[first] - ok[first])
        row = found[item] + rank - 1
        keep = ok & (row < need[item])
        flat = jnp.where(keep, item * capacity + row, n_items * capacity)  # OOB: dropped
        cmds = cmds.at[flat].set(c, mode="drop")
        rot = rot.at[flat].set(fk.rotation, mode="drop")
        trans = trans.at[flat].set(fk.translation, mode="drop")
        found = found + jax.ops.segment_sum(keep.astype(found.dtype), item, n_items)
        drawn = drawn + jnp.clip(slots - start, 0, alloc)
        kept_end = jax.ops.segment_max(jnp.where(keep, j + 1, 0), item, n_items)
        last = jnp.maximum(last, kept_end.astype(last.dtype))
        return found, drawn, last, cmds, rot, trans, rounds + 1

    def cond(state):
        found, drawn = state[0], state[1]
        return jnp.any((found < need) & (drawn < max_draws))

    nan = jnp.nan
    init = (
        jnp.zeros(n_items, jnp.int32),
        jnp.zeros(n_items, jnp.int32),
        jnp.zeros(n_items, jnp.int32),
        jnp.full((n_items * capacity, 6), nan),
        jnp.full((n_items * capacity, 3, 3), nan),
        jnp.full((n_items * capacity, 3), nan),
        jnp.asarray(0),
    )
    found, drawn, last, cmds, rot, trans, _ = jax.lax.while_loop(cond, body, init)
    return ReachableDraws(
        commands=cmds.reshape(n_items, capacity, 6),
        rotation=rot.reshape(n_items, capacity, 3, 3),
        translation=trans.reshape(n_items, capacity, 3),
        found=found,
        drawn=jnp.where(found >= need, last, drawn),  # every draw when too few were found
    )


SLOTS = 4096  # candidate draws solved per sampling round


@functools.partial(jax.jit, static_argnames=("n", "span", "max_draws"))
def sample_commands(
    key: Array,
    geometry: Geometry,
    n: int,
    *,
    span: tuple[float, float] = PAPER_SPAN_M,
    max_draws: int | None = None,
    mode: WorkingMode = WorkingMode(),
) -> tuple[Array, Array, Array, Array]:
    """`n` leg-command sets, uniform in `span` (metres), that `geometry` can reach.

    Returns `(commands (n, 6), rotation (n, 3, 3), translation (n, 3), found)`: the poses are
    FK under `geometry`; if `found < n` (after `max_draws`, default `64 n`, draws) the
    missing rows are NaN.

    Conventions:
        - Frame: Poses: R maps {P} to {B}, t in {B}.
        - Units: Metres.
        - Shape: `(n, 6)`, `(n, 3, 3)`, `(n, 3)`, scalar `found`.
        - Paper: Section 4.2's verification commands.
    """
    geometry = as_float64(geometry)
    batch = jax.tree.map(lambda a: a[None], geometry)
    d = sample_reachable(
        key[None], batch, jnp.zeros(1, jnp.int32), jnp.full(1, -1), jnp.zeros(1),
        jnp.full(1, n), capacity=n, span=span, max_draws=max_draws or 64 * n,
        slots=min(SLOTS, 64 * n), mode=mode,
    )  # fmt: skip
    return d.commands[0], d.rotation[0], d.translation[0], d.found[0]


def campaign_items(key: Array, fixed_lengths: Array):
    """Per-leg sampling settings of one fixed-leg campaign: `(keys (6,), fixed_leg (6,),
    fixed_length (6,))`, leg i's group drawn from `fold_in(key, i)`."""
    legs = jnp.arange(6)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(legs)
    return keys, legs, jnp.broadcast_to(fixed_lengths, (6,))


@functools.partial(jax.jit, static_argnames=("configurations", "span", "max_draws"))
def _simulate(key, geometry, noise, fixed_lengths, configurations, span, max_draws, mode):
    k_draw, k_noise = jax.random.split(key)
    keys, legs, lengths = campaign_items(k_draw, fixed_lengths)
    d = sample_reachable(
        keys, jax.tree.map(lambda a: a[None], geometry), jnp.zeros(6, jnp.int32), legs,
        lengths, jnp.full(6, configurations), capacity=configurations, span=span,
        max_draws=max_draws, slots=SLOTS, mode=mode,
    )  # fmt: skip
    m = 6 * configurations
    cmds, rot, trans = (
        d.commands.reshape(m, 6),
        d.rotation.reshape(m, 3, 3),
        d.translation.reshape(m, 3),
    )
    noisy_r, noisy_t = jax.vmap(lambda k, r, t: add_pose_noise(k, r, t, noise[0], noise[1]))(
        jax.random.split(k_noise, m), rot, trans
    )
    return SimulatedCampaign(
        measurements=Measurements(jnp.repeat(legs + 1, configurations), cmds, noisy_r, noisy_t),
        true_rotation=rot,
        true_translation=trans,
        reachable=d.found,
        drawn=d.drawn,
        complete=d.found >= configurations,
    )


def simulate_measurements(
    key: Array,
    geometry: Geometry,
    *,
    configurations: int = 18,
    noise: str | tuple[float, float] = "none",
    fixed_lengths: float | Array = PAPER_FIXED_LENGTH_M,
    span: tuple[float, float] = PAPER_SPAN_M,
    max_draws: int | None = None,
    mode: WorkingMode = WorkingMode(),
) -> SimulatedCampaign:
    """Simulate the fixed-leg measurement campaign of Fig. 2 on the platform `geometry`.

    For each leg i: hold its command at `fixed_lengths[i]` (paper: leg 1 at 1 m), draw the
    other five uniformly in `span` (paper: 1.2 +- 0.125 m), solve FK under `geometry` and
    keep the first `configurations` draws with a valid solution (giving up after
    `max_draws`, default 256 per configuration: in the paper's setup 2-40 % of draws are
    reachable, depending on the leg and the platform), then add Table II noise `noise`.

    Args:
        key: PRNG key.
        geometry: the platform measured (the "true" geometry).
        configurations: configurations per leg, m.
        noise: a Table II type ("none", "I".."V") or `(rotation_rad, position_m)`.
        fixed_lengths: scalar or `(6,)` fixed commands, metres.
        span: `(low, high)` for the moving legs, metres.
        max_draws: random draws per leg before giving up.
        mode: the working mode a pose must be in.
    Returns:
        `SimulatedCampaign`; check `complete` before using the data.

    Conventions:
        - Frame: Poses: R maps {P} to {B}, t in {B}.
        - Units: Metres; noise half-widths in rad and m.
        - Shape: `6 * configurations` rows: `commands (6 m, 6)`, `rotation (6 m, 3, 3)`,
          `translation (6 m, 3)`.
        - Paper: Section 3.1's procedure (Fig. 2), section 4.2, Table II.
    """
    rot_w, pos_w = noise_half_widths(noise)
    fixed = jnp.broadcast_to(jnp.asarray(fixed_lengths, jnp.float64), (6,))
    span = (float(span[0]), float(span[1]))
    return _simulate(
        key,
        as_float64(geometry),
        jnp.array([rot_w, pos_w]),
        fixed,
        configurations,
        span,
        max_draws or 256 * configurations,
        mode,
    )


DEFAULT_WORKSPACE = (0.05, 0.05, 0.05, 10.0)  # free poses: +-DX, DY, DZ m, tilt deg
FREE_POSE_TOLERANCE_M = 1e-9  # FK from home must return the drawn pose this closely


@functools.partial(jax.jit, static_argnames=("count",))
def _free_pose_round(key, geometry, centre, half_widths, tilt_rad, span, count, mode):
    """`count` candidate poses: translation uniform in `centre ± half_widths`, rotation
    vector uniform in the ball of radius `tilt_rad` (by rejection from its cube, 0.52
    accepted); a candidate is valid when its commands (IK under `geometry`) lie in `span`,
    it is in the working mode, and FK from the home pose returns it (the machine's own
    assembly branch). Only the candidates those closed-form conditions keep are solved from
    the home pose: the others start at their own pose, which their commands' residual is
    zero at, so they take no Newton step and the batch's loop ends with the kept
    candidates' solves (it ran to the iteration limit for any candidate with no solution
    from home, most of them outside the ball or the span). The kept ones' solves are the
    same, so the valid set and its poses are too."""
    kt, kr = jax.random.split(key)
    t = centre + jax.random.uniform(kt, (count, 3), minval=-1.0, maxval=1.0) * half_widths
    w = jax.random.uniform(kr, (count, 3), minval=-1.0, maxval=1.0)
    in_ball = jnp.sum(w * w, axis=-1) <= 1.0
    rot = jax.vmap(so3_exp)(w * tilt_rad)
    cmds = _inverse_kinematics(geometry, rot, t)
    in_span = jnp.all((cmds >= span[0]) & (cmds <= span[1]), axis=-1)
    mode_ok = jax.vmap(lambda r, x: in_working_mode(geometry, r, x, mode))(rot, t)
    cheap = in_ball & in_span & mode_ok
    home_r, home_t = jax.vmap(lambda c: home_pose(geometry, c))(cmds)
    start = (jnp.where(cheap[:, None, None], home_r, rot), jnp.where(cheap[:, None], home_t, t))
    fk = forward_kinematics(geometry, cmds, start, mode=mode)
    back = jnp.max(jnp.abs(fk.translation - t), axis=-1) <= FREE_POSE_TOLERANCE_M
    back &= jnp.max(jnp.abs(fk.rotation - rot), axis=(-2, -1)) <= FREE_POSE_TOLERANCE_M
    valid = cheap & fk.valid & back
    return cmds, rot, t, valid


@functools.partial(jax.jit, static_argnames=("count", "max_rounds"))
def sample_free_poses(
    key: Array,
    geometry: Geometry,
    count: int,
    centre: Array,
    workspace: Array,
    span: Array,
    *,
    max_rounds: int = 64,
    mode: WorkingMode = WorkingMode(),
) -> ReachableDraws:
    """The first `count` valid free poses of `key`'s stream (pure, jit- and vmap-friendly):
    round r draws `4 count` candidates from `fold_in(key, r)` in `centre ± workspace[:3]`
    (m) with a rotation vector in the ball of `workspace[3]` (rad), valid as
    `_free_pose_round` says, until `count` are kept or `max_rounds` have run. Returns
    `ReachableDraws` with one item (`found`, `drawn` scalars); missing rows are NaN."""
    batch = 4 * count

    def body(state):
        r, found, drawn, cmds, rot, trans = state
        c, R, t, ok = _free_pose_round(jax.random.fold_in(key, r), geometry, centre,
                                       workspace[:3], workspace[3], span, batch, mode)  # fmt: skip
        row = found + jnp.cumsum(ok) - 1
        keep = ok & (row < count)
        at = jnp.where(keep, row, count)  # out of range: dropped
        cmds = cmds.at[at].set(c, mode="drop")
        rot = rot.at[at].set(R, mode="drop")
        trans = trans.at[at].set(t, mode="drop")
        new = found + jnp.sum(keep)
        last = jnp.max(jnp.where(keep, jnp.arange(1, batch + 1), 0))
        drawn = drawn + jnp.where(new >= count, last, batch)
        return r + 1, new, drawn, cmds, rot, trans

    def cond(state):
        return (state[0] < max_rounds) & (state[1] < count)

    nan = jnp.nan
    init = (0, jnp.asarray(0), jnp.asarray(0), jnp.full((count, 6), nan),
            jnp.full((count, 3, 3), nan), jnp.full((count, 3), nan))  # fmt: skip
    _, found, drawn, cmds, rot, trans = jax.lax.while_loop(cond, body, init)
    return ReachableDraws(cmds, rot, trans, found, drawn)


def free_pose_centre(geometry: Geometry, span: tuple[float, float]) -> Array:
    """The default centre of a free-pose workspace: the home pose (`home_pose`) with every
    reading at the middle of `span`."""
    return home_pose(geometry, jnp.full(6, 0.5 * (span[0] + span[1])))[1]


def simulate_free_poses(
    key: Array,
    geometry: Geometry,
    count: int,
    *,
    workspace: tuple[float, float, float, float] = DEFAULT_WORKSPACE,
    noise: str | tuple[float, float] = "none",
    span: tuple[float, float] = PAPER_SPAN_M,
    centre: Array | None = None,
    mode: WorkingMode = WorkingMode(),
    max_rounds: int = 64,
) -> SimulatedCampaign:
    """A free-pose campaign, as a controller that takes Cartesian commands measures it:
    `count` poses drawn uniformly in a workspace around the home pose, commanded by inverse
    kinematics under the platform `geometry` (the truth, reading scale included), rows with
    `fixed_leg` 0, and Table II `noise` on the measured poses.

    Args:
        key: PRNG key (the campaign is a pure function of it).
        geometry: the platform measured.
        count: poses to draw.
        workspace: `(DX, DY, DZ, TILT_DEG)`: translation within ± DX, DY, DZ (m) of the
            centre, rotation vector within a ball of TILT_DEG degrees.
        noise: a Table II type or `(rotation_rad, position_m)` half-widths.
        span: the readings every pose's commands must lie in, metres.
        centre: `(3,)` workspace centre in {B}; default the home pose of `home_pose` with
            every reading at the middle of `span`.
        mode: the working mode every pose must be in.
        max_rounds: rounds of `4 count` candidates before giving up.
    Returns:
        `SimulatedCampaign`: `reachable` and `drawn` are `(1,)` (poses kept, drawn),
        `complete` `(1,)`; missing rows (when not complete) have NaN values.

    Conventions:
        - Frame: Poses in {B}: R maps {P} to {B}, `centre` in {B}.
        - Units: Metres, degrees for `TILT_DEG`, radians for noise.
        - Shape: `count` rows: `commands (count, 6)`, `rotation (count, 3, 3)`, `translation (count,
          3)`.
        - Paper: Problem 2 (IK) for each pose, Table II noise; free poses are beyond the paper.
    """
    geometry = as_float64(geometry)
    dx, dy, dz, tilt_deg = (float(v) for v in workspace)
    if min(dx, dy, dz, tilt_deg) < 0:
        raise ValueError(f"workspace: half-widths must be >= 0, got {workspace}")
    span = (float(span[0]), float(span[1]))
    if centre is None:
        centre = free_pose_centre(geometry, span)
    centre = jnp.asarray(centre, jnp.float64)
    rot_w, pos_w = noise_half_widths(noise)
    d = sample_free_poses(
        key, geometry, count, centre, jnp.array([dx, dy, dz, np.deg2rad(tilt_deg)]),
        jnp.asarray(span), max_rounds=max_rounds, mode=mode,
    )  # fmt: skip
    found, drawn = int(d.found), int(d.drawn)
    cmds, rots, trans = (np.asarray(a) for a in (d.commands, d.rotation, d.translation))
    noisy_r, noisy_t = jax.vmap(lambda k, r, t: add_pose_noise(k, r, t, rot_w, pos_w))(
        jax.random.split(jax.random.fold_in(key, max_rounds), count), rots, trans
    )
    return SimulatedCampaign(
        measurements=Measurements(np.zeros(count, np.int64), cmds, noisy_r, noisy_t),
        true_rotation=rots,
        true_translation=trans,
        reachable=np.array([found]),
        drawn=np.array([drawn]),
        complete=np.array([found >= count]),
    )
