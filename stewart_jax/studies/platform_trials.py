"""Monte Carlo studies of `calibrate` on a user's platform (`stewart-jax study`).

The paper's study (`paper_trials.run_trials`) runs its own procedure: the per-leg method from the
nominal on a fixed-leg campaign. A study of one's own platform asks what `calibrate` will
deliver on it: the joint or per-leg method with its starts, the reading-scale model, the
fixed-leg procedure, free poses or a designed plan, Table II noise at several levels.

One trial is a pure function of its key `fold_in(key, i)` (trial i): a true platform
(`perturb_geometry` of the nominal), its campaign drawn once at the largest size, one set of
unit noise draws, and fresh verification commands; every study point (configurations a
leg, noise half-widths) uses the first m configurations of each leg and its own noise scale
on the same draws (common random numbers). The fit is `calibration.kernel.fit_rows`, the same
kernel as `calibrate` and `calibrate_batch`.

Campaign defaults follow the nominal (`campaign_defaults`): the fixed-leg procedure and the
readings' span of the paper, scaled to the platform's home-pose leg lengths, so that a
platform with 0.9 m legs is not sampled in the paper's 1.2 m span."""

import dataclasses
import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..calibration.kernel import RowLayout, fit_rows
from ..campaign.measurement import (
    MIN_CONFIGURATIONS,
    MIN_JOINT_CONFIGURATIONS,
    MIN_SCALE_CONFIGURATIONS,
    PAPER_FIXED_LENGTH_M,
    PAPER_SPAN_M,
    Measurements,
)
from ..campaign.simulation import (
    DEFAULT_WORKSPACE,
    free_pose_centre,
    sample_free_poses,
    scaled_pose_noise,
)
from ..model.geometry import (
    Geometry,
    as_float64,
    from_joint_parameters,
    joint_parameters,
    perturb_geometry,
    readings_of,
    zhuang_roth_1993,
)
from ..model.kinematics import WorkingMode, forward_kinematics
from ..numerics.linalg import after
from .distributed import block_function
from .paper_trials import StudyPoint, _sample, verification_errors

CAMPAIGNS = ("fixed-leg", "free", "plan")

# The paper's campaign relative to its home-pose reading (1.2 m, every leg): the fixed leg
# at 1.0 m, the moving legs in 1.2 +- 0.125 m.
PAPER_HOME_READING_M = 0.5 * (PAPER_SPAN_M[0] + PAPER_SPAN_M[1])
# The paper's home height over its base radius: the height at which every paper leg reads
# PAPER_HOME_READING_M (the plate parallel to the base, centred).
_PAPER_D = np.asarray(zhuang_roth_1993().base - zhuang_roth_1993().plate)
PAPER_HOME_HEIGHT_RATIO = float(
    math.sqrt(PAPER_HOME_READING_M**2 - np.mean(np.sum(_PAPER_D[:, :2] ** 2, axis=-1)))
)


def base_radius(geometry: Geometry) -> float:
    """Mean distance of the base joints from the base z-axis, metres."""
    return float(np.mean(np.linalg.norm(np.asarray(geometry.base)[:, :2], axis=-1)))


def home_readings(geometry: Geometry, home_height_m: float) -> np.ndarray:
    """`(6,)` transducer readings at the home pose: R = I, plate origin at `(0, 0,
    home_height_m)` in {B}."""
    v = np.asarray(geometry.base) - np.asarray(geometry.plate) - [0.0, 0.0, home_height_m]
    return np.asarray(readings_of(geometry, np.linalg.norm(v, axis=-1)))


def campaign_defaults(geometry: Geometry, home_height_m: float | None = None) -> dict:
    """The paper's campaign scaled to `geometry`: the home pose (R = I, centred, at
    `home_height_m`, default the paper's height-to-base-radius ratio times the platform's
    base radius), its mean reading L, the fixed leg at `L / 1.2`, the moving legs in `L (1
    +- 0.125 / 1.2)` (metres). For the paper's geometry these are its 1 m and 1.2 +- 0.125 m.
    Returns `{"home_height_m", "home_height_source", "home_readings_m", "fixed_length_m",
    "span_m"}`."""
    source = "given"
    if home_height_m is None:
        home_height_m = PAPER_HOME_HEIGHT_RATIO * base_radius(geometry)
        source = "the paper's height / base radius ratio times this base radius"
    readings = home_readings(geometry, home_height_m)
    if not (np.all(np.isfinite(readings)) and np.all(readings > 0)):
        raise ValueError(f"home height {home_height_m:g} m: no positive leg readings there")
    mean = float(np.mean(readings))
    ratio = mean / PAPER_HOME_READING_M
    return {
        "home_height_m": float(home_height_m),
        "home_height_source": source,
        "home_readings_m": readings.tolist(),
        "fixed_length_m": PAPER_FIXED_LENGTH_M * ratio,
        "span_m": [PAPER_SPAN_M[0] * ratio, PAPER_SPAN_M[1] * ratio],
    }


@dataclasses.dataclass(frozen=True)
class CalibrationStudy:
    """What a trial of a platform study does (static: hashable, not traced).

    Attributes:
        campaign: "fixed-leg" (`capacity` configurations a leg are drawn; a point uses its
            first m), "free" (`free_poses` poses in `workspace`, commanded by inverse
            kinematics under the truth) or "plan" (a plan's rows, measured where the true
            platform reaches them).
        method, leg_scale, pose_noise, max_iterations: as `calibrate`'s (least squares).
        perturbation_m, offset_perturbation_m, scale_perturbation: half-widths of the true
            platform's joint, offset and reading-scale errors (`perturb_geometry`).
        fixed_length_m, span_m: the fixed leg's command and the moving legs' range (m); the
            verification commands are drawn in `span_m` too (fixed-leg and plan campaigns).
        workspace: free poses `(DX, DY, DZ m, TILT deg)` around `free_pose_centre`; the
            free campaign's verification poses are drawn there too.
        free_poses: poses of a free campaign.
        capacity: configurations a leg of a fixed-leg campaign (the sweep's largest m).
        verification_poses: fresh poses per trial to score the calibration on.
        draws_per_configuration: random draws per configuration before a fixed-leg or
            verification draw is given up (the trial is then invalid, and counted).
        mode: the working mode a pose must be in.
    """

    campaign: str = "fixed-leg"
    method: str = "joint"
    leg_scale: bool = False
    pose_noise: tuple[float, float] | None = None
    max_iterations: int = 100
    perturbation_m: float = 0.03
    offset_perturbation_m: float = 0.01
    scale_perturbation: float = 0.0
    fixed_length_m: float = PAPER_FIXED_LENGTH_M
    span_m: tuple[float, float] = PAPER_SPAN_M
    workspace: tuple[float, float, float, float] = DEFAULT_WORKSPACE
    free_poses: int = 0
    capacity: int = 18
    verification_poses: int = 30
    draws_per_configuration: int = 256
    mode: WorkingMode = WorkingMode()

    def check(self, plan_fixed_leg=None) -> None:
        """Raise `ValueError` naming what cannot be studied."""
        if self.campaign not in CAMPAIGNS:
            raise ValueError(f"campaign {self.campaign!r}: expected one of {', '.join(CAMPAIGNS)}")
        if self.method not in ("joint", "per-leg"):
            raise ValueError(f"method {self.method!r}: a study runs the joint or per-leg method")
        if self.leg_scale and self.method != "joint":
            raise ValueError("the reading scale (--leg-scale) needs the joint method")
        if self.method == "per-leg" and self.campaign == "free":
            raise ValueError("free poses have no fixed-leg groups: use the joint method")
        if not self.span_m[0] < self.span_m[1]:
            raise ValueError(f"span: low {self.span_m[0]} must be below high {self.span_m[1]}")
        if self.campaign == "free" and self.free_poses < 1:
            raise ValueError("a free campaign needs free_poses >= 1")
        need = MIN_SCALE_CONFIGURATIONS if self.leg_scale else MIN_JOINT_CONFIGURATIONS
        if self.campaign == "free" and self.free_poses < need:
            raise ValueError(f"{self.free_poses} free poses: the joint method needs at least "
                             f"{need}")  # fmt: skip
        if self.campaign == "plan":
            fixed = np.asarray(plan_fixed_leg)
            counts = [int(np.sum(fixed == i + 1)) for i in range(6)]
            if self.method == "per-leg" and min(counts) < MIN_CONFIGURATIONS:
                leg = int(np.argmin(counts))
                raise ValueError(f"plan: leg {leg + 1} has {counts[leg]} fixed-leg rows; the "
                                 f"per-leg method needs {MIN_CONFIGURATIONS}")  # fmt: skip
            if len(fixed) < need:
                raise ValueError(f"plan: {len(fixed)} rows; the joint method needs {need}")

    def min_configurations(self) -> int:
        """The fewest configurations a leg a fixed-leg campaign can have."""
        if self.method == "per-leg":
            return MIN_CONFIGURATIONS
        need = MIN_SCALE_CONFIGURATIONS if self.leg_scale else MIN_JOINT_CONFIGURATIONS
        return -(-need // 6)

    def fixed_legs(self, plan_fixed_leg=None) -> np.ndarray:
        """`(N,)` the fixed leg (1-6, 0 for none) of each campaign row."""
        if self.campaign == "fixed-leg":
            return np.repeat(np.arange(1, 7), self.capacity)
        if self.campaign == "free":
            return np.zeros(self.free_poses, int)
        return np.asarray(plan_fixed_leg)

    def layout(self, plan_fixed_leg=None) -> RowLayout:
        """The campaign's rows by fixed leg."""
        return RowLayout.of(self.fixed_legs(plan_fixed_leg))

    def stages(self, configurations: int, plan_fixed_leg=None):
        """The fit's stages for a point, as `calibrate` would choose them for that
        campaign."""
        if self.campaign == "fixed-leg":
            small = RowLayout.of(np.repeat(np.arange(1, 7), configurations))
            return small.stages(self.method)[:2]
        return self.layout(plan_fixed_leg).stages(self.method)[:2]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CalibrationTrials:
    """Results of a batch of platform-study trials: fields `(T, P)` for T trials and P
    points, the nominal's errors `(T,)`. Errors against the true platform: joint centres
    `[b, p]` (RMS and max over the 36 coordinates) and offsets in metres, reading scales
    dimensionless; verification pose errors (mean and max over the poses with a valid FK
    solution under both geometries, `verification_scored` of them) in metres and radians.
    `rows_used`: rows the fit had; `legs_failed`: legs that did not converge or are
    rank-deficient. A trial is `valid` when its campaign and verification are complete,
    a start existed and every leg converged at full rank."""

    param_err_rms_m: Array
    param_err_max_m: Array
    offset_err_max_m: Array
    scale_err_max: Array
    pos_err_mean_m: Array
    pos_err_max_m: Array
    rot_err_mean_rad: Array
    rot_err_max_rad: Array
    verification_scored: Array
    rows_used: Array
    iterations_max: Array
    condition_number_max: Array
    legs_failed: Array
    campaign_complete: Array
    verification_complete: Array
    valid: Array
    nominal_pos_err_mean_m: Array
    nominal_rot_err_mean_rad: Array


def trial_keys(key: Array, start: int, count: int) -> Array:
    """Keys of trials `start .. start + count - 1`: trial i's is `fold_in(key, i)`, whatever
    the study's size or how it is split."""
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(start, start + count))


def _truths(keys, nominal, study):
    return jax.vmap(lambda k: perturb_geometry(
        jax.random.fold_in(k, 0x7275), nominal, study.perturbation_m,
        study.offset_perturbation_m, study.scale_perturbation,
    ))(keys)  # fmt: skip


def _sample_fixed_leg(k_campaign, k_verify, truths, study):
    """Fixed-leg groups `(T, 6 capacity)` rows and their sizes found `(T, 6)`, and the
    verification draws, in one sampler call (`paper_trials._sample`)."""
    rows, ver = _sample(k_campaign, k_verify, truths, study)
    n, cap = k_verify.shape[0], study.capacity
    found = rows.found.reshape(n, 6)
    available = (jnp.arange(cap) < found[..., None]).reshape(n, 6 * cap)
    camp = (
        rows.rotation.reshape(n, 6 * cap, 3, 3),
        rows.translation.reshape(n, 6 * cap, 3),
        rows.commands.reshape(n, 6 * cap, 6),
        available,
    )
    return (camp, found), ver


def _free(keys, truths, study, count):
    """`count` free poses per trial in the study's workspace (rows, available, found)."""
    span = jnp.asarray(study.span_m)
    dx, dy, dz, tilt = study.workspace
    ws = jnp.array([dx, dy, dz, math.radians(tilt)])

    def one(k, g):
        centre = free_pose_centre(g, study.span_m)
        return sample_free_poses(k, g, count, centre, ws, span, mode=study.mode)

    return jax.vmap(one)(keys, truths)


def _campaign(k_campaign, k_verify, truths, plan_commands, study):
    """Every trial's campaign rows `(rotation, translation, commands, available)` `(T, N,
    ...)`, its fixed-leg group sizes found `(T, 6)` (fixed-leg) and its verification draws
    `ReachableDraws` `(T, V)`."""
    if study.campaign == "fixed-leg":
        (rows, found), ver = _sample_fixed_leg(k_campaign, k_verify, truths, study)
        return rows, found, ver
    if study.campaign == "free":
        d = _free(k_campaign, truths, study, study.free_poses)
        ver = _free(k_verify, truths, study, study.verification_poses)
        available = jnp.arange(study.free_poses) < d.found[:, None]
        return (d.rotation, d.translation, d.commands, available), None, ver
    _, ver = _sample(k_campaign, k_verify, truths, study, campaign=False)
    fk = jax.vmap(lambda g: forward_kinematics(g, plan_commands, mode=study.mode))(truths)
    cmds = jnp.broadcast_to(plan_commands, fk.translation.shape[:-1] + (6,))
    return (fk.rotation, fk.translation, cmds, fk.valid), None, ver


def _point_rows(study, available, unit, rotation, translation, m, noise):
    """A point's used rows `(N,)` (for a fixed-leg campaign the first m configurations of
    each group) and its noisy poses, from a trial's rows and unit noise draws `(2, N, 3)`."""
    used = available
    if study.campaign == "fixed-leg":
        used = available & (jnp.arange(available.shape[0]) % study.capacity < m)
    r, t = jax.vmap(lambda w, e, R, T: scaled_pose_noise(w, e, R, T, *noise))(
        unit[0], unit[1], rotation, translation
    )
    return used, r, t


def _complete(used, layout, study):
    """Whether a trial's used rows `(N,)` are a campaign `calibrate` accepts."""
    need = MIN_SCALE_CONFIGURATIONS if study.leg_scale else MIN_JOINT_CONFIGURATIONS
    if study.method == "joint":
        return jnp.sum(used) >= need
    counts = jnp.sum(layout.group_mask(used), axis=-1)
    return jnp.all(counts >= MIN_CONFIGURATIONS)


def _calibration_trials(keys, nominal, plan_commands, ms, noises, study, groups):
    """`groups`: per static stage configuration, `((per_leg, lifts), layout, point
    indices)`."""
    truths = _truths(keys, nominal, study)
    split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
    k_campaign, k_noise, k_verify = split[:, 0], split[:, 1], split[:, 2]
    (rot, trans, cmds, available), found, ver = _campaign(
        k_campaign, k_verify, truths, plan_commands, study
    )
    rows = rot.shape[1]
    # rows not drawn or not reached hold finite placeholders (masked out of the fit)
    mid = 0.5 * (study.span_m[0] + study.span_m[1])
    rot = jnp.where(available[..., None, None], rot, jnp.eye(3))
    trans = jnp.where(available[..., None], trans, 0.0)
    cmds = jnp.where(available[..., None], cmds, mid)
    unit = jax.vmap(lambda k: jax.random.uniform(k, (2, rows, 3), minval=-1.0, maxval=1.0))(
        k_noise
    )
    nominal_x = joint_parameters(nominal)

    def per_point(stages, layout, rot, trans, cmds, available, unit, m, noise):
        used, r, t = _point_rows(study, available, unit, rot, trans, m, noise)
        fit = fit_rows(
            nominal_x, r, t, cmds, used.astype(jnp.float64), layout, method=study.method,
            leg_scale=study.leg_scale, pose_noise=study.pose_noise,
            max_iterations=study.max_iterations, stages=stages,
        )  # fmt: skip
        return fit["x"], fit["diagnostics"], fit["no_start"], used, _complete(used, layout, study)

    xs, diags, no_starts, useds, completes, order = [], [], [], [], [], []
    before = ()
    for stages, layout, members in groups:
        idx = jnp.asarray(members)
        # each group's fits wait for the group before: the LAPACK calls of the program's
        # kernels form one chain, as each kernel's own do (numerics.linalg.after)
        group_rot = after(rot, before)

        def per_trial(rot, trans, cmds, available, unit, stages=stages, layout=layout, idx=idx):
            fn = functools.partial(per_point, stages, layout, rot, trans, cmds, available, unit)
            return jax.vmap(fn)(ms[idx], noises[idx])

        x, d, no_start, used, complete = jax.vmap(per_trial)(group_rot, trans, cmds, available,
                                                             unit)  # fmt: skip
        before = (x, d)
        xs.append(x)
        diags.append(d)
        no_starts.append(no_start)
        useds.append(used)
        completes.append(complete)
        order.extend(members)
    inverse = np.argsort(np.asarray(order))

    def cat(parts):
        return jax.tree.map(lambda *a: jnp.concatenate(a, axis=1)[:, inverse], *parts)

    x, diag, no_start, used, complete = (cat(p) for p in (xs, diags, no_starts, useds, completes))
    err, nominal_err = verification_errors(ver, from_joint_parameters(x), nominal, study.mode)
    true_x = jnp.concatenate([truths.base, truths.plate], axis=-1)[:, None]  # (n, 1, 6, 6)
    dx = x[..., :6] - true_x
    scale = x[..., 7] if x.shape[-1] == 8 else jnp.zeros(x.shape[:-1])
    n_par = diag.singular_values.shape[-1]
    failed = ~diag.converged | (diag.rank < n_par)
    verification_complete = jnp.broadcast_to((ver.found >= study.verification_poses)[:, None],
                                             complete.shape)  # fmt: skip
    scored = jnp.sum(err.valid, axis=-1)
    valid = complete & verification_complete & (scored > 0) & ~no_start & ~jnp.any(failed, -1)
    if found is not None:  # a fixed-leg point needs m configurations in every group
        complete = complete & jnp.all(found[:, None, :] >= ms[None, :, None], axis=-1)
        valid = valid & complete
    return CalibrationTrials(
        param_err_rms_m=jnp.sqrt(jnp.mean(dx**2, axis=(-2, -1))),
        param_err_max_m=jnp.max(jnp.abs(dx), axis=(-2, -1)),
        offset_err_max_m=jnp.max(jnp.abs(x[..., 6] - truths.offsets[:, None]), axis=-1),
        scale_err_max=jnp.max(jnp.abs(scale - truths.scale[:, None]), axis=-1),
        pos_err_mean_m=jnp.nanmean(err.position_m, axis=-1),
        pos_err_max_m=jnp.nanmax(err.position_m, axis=-1),
        rot_err_mean_rad=jnp.nanmean(err.rotation_rad, axis=-1),
        rot_err_max_rad=jnp.nanmax(err.rotation_rad, axis=-1),
        verification_scored=scored,
        rows_used=jnp.sum(used, axis=-1),
        iterations_max=jnp.max(diag.iterations, axis=-1),
        condition_number_max=jnp.max(diag.condition_number, axis=-1),
        legs_failed=jnp.sum(failed, axis=-1),
        campaign_complete=complete,
        verification_complete=verification_complete,
        valid=valid,
        nominal_pos_err_mean_m=jnp.nanmean(nominal_err.position_m, axis=-1),
        nominal_rot_err_mean_rad=jnp.nanmean(nominal_err.rotation_rad, axis=-1),
    )


def _point_groups(study, points, plan_fixed_leg):
    groups = {}
    for k, pt in enumerate(points):
        groups.setdefault(study.stages(pt.configurations, plan_fixed_leg), []).append(k)
    layout = study.layout(plan_fixed_leg)
    return tuple((stages, layout, tuple(members)) for stages, members in groups.items())


def calibration_trials(
    keys: Array,
    nominal: Geometry,
    points: Sequence[StudyPoint],
    study: CalibrationStudy = CalibrationStudy(),
    *,
    plan: tuple[np.ndarray, np.ndarray] | None = None,
) -> CalibrationTrials:
    """A batch of platform-study trials, one per key `(T, 2)`, each at every point.

    `points`: `StudyPoint`s; for a fixed-leg campaign `configurations` is m a leg (at most
    `study.capacity`), for free poses and plans it is ignored (every row). `plan`: `(fixed_leg
    (N,), commands (N, 6))` for a plan campaign. A trial's results depend only on its key:
    batching, devices and processes change nothing.
    """
    points = tuple(points)
    _check(study, points, plan)
    fn, args = _trials_call(nominal, points, study, plan, devices=1)
    return fn(jnp.asarray(keys), *args)


def _check(study, points, plan) -> None:
    """`ValueError` naming what the study cannot run: the study itself, a plan given for
    the wrong campaign, a point's configurations."""
    if (study.campaign == "plan") != (plan is not None):
        raise ValueError("a plan campaign needs plan=(fixed_leg, commands), and only it")
    study.check(None if plan is None else np.asarray(plan[0]))
    for pt in points:
        if study.campaign == "fixed-leg" and not 1 <= pt.configurations <= study.capacity:
            raise ValueError(f"{pt.name}: configurations must be in 1..{study.capacity}, "
                             f"got {pt.configurations}")  # fmt: skip
        low = study.min_configurations()
        if study.campaign == "fixed-leg" and pt.configurations < low:
            raise ValueError(f"{pt.name}: the {study.method} method needs at least {low} "
                             "configurations a leg")  # fmt: skip


def _trials_call(nominal, points, study, plan, devices):
    """The compiled trials function for `devices` local devices and its arguments after
    the keys."""
    plan_fixed = None if plan is None else np.asarray(plan[0])
    plan_commands = np.zeros((1, 6)) if plan is None else np.asarray(plan[1], np.float64)
    ms = np.array([pt.configurations for pt in points])
    noises = np.array([pt.noise for pt in points], np.float64)
    fn = _compiled_trials(study, _point_groups(study, points, plan_fixed), devices)
    return fn, (as_float64(nominal), plan_commands, ms, noises)


@functools.lru_cache(maxsize=16)
def _compiled_trials(study, groups, devices):
    """One jitted trials function per study, point grouping and local device count
    (cached: a notebook's second study of the same shape does not recompile)."""
    fn = functools.partial(_calibration_trials, study=study, groups=groups)
    return block_function(fn, devices)


RESULT_FIELDS = tuple(f.name for f in dataclasses.fields(CalibrationTrials))


@functools.partial(jax.jit, static_argnames=("study",))
def _trial_campaign(keys, truths, plan_commands, m, noise, study):
    split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
    (rot, trans, cmds, available), _, _ = _campaign(
        split[:, 0], split[:, 2], truths, plan_commands, study
    )
    rows = rot.shape[1]
    unit = jax.random.uniform(split[0, 1], (2, rows, 3), minval=-1.0, maxval=1.0)
    used, r, t = _point_rows(study, available[0], unit, rot[0], trans[0], m, noise)
    return r, t, cmds[0], used


def trial_campaign(key: Array, index: int, nominal: Geometry, point: StudyPoint,
                   study: CalibrationStudy = CalibrationStudy(), *, plan=None):  # fmt: skip
    """The true platform and the measured campaign of trial `index` of a study with `key`
    at `point` (the rows its fit used, in the campaign's order), as `(truth Geometry,
    Measurements)`: to look at one trial, or to calibrate it with `calibrate`."""
    nominal = as_float64(nominal)
    keys = trial_keys(key, index, 1)
    truths = _truths(keys, nominal, study)
    plan_commands = jnp.zeros((1, 6)) if plan is None else jnp.asarray(plan[1], jnp.float64)
    noise = jnp.asarray(point.noise)
    r, t, c, used = jax.device_get(
        _trial_campaign(keys, truths, plan_commands, point.configurations, noise, study)
    )
    fixed = study.fixed_legs(None if plan is None else plan[0])
    keep = np.flatnonzero(used)
    truth = jax.tree.map(lambda a: np.asarray(a[0]), truths)
    return truth, Measurements(fixed[keep], c[keep], r[keep], t[keep])
