"""Monte Carlo studies of the calibration, and the paper's simulation study (section 4.2).

One trial is a pure function of a PRNG key: perturb the nominal into a true platform,
simulate the fixed-leg campaign (m configurations a leg, Table II noise), identify the six
legs, and verify on fresh leg commands (FK under the truth vs the identified geometry, and vs
the uncalibrated nominal). `run_trials` computes a batch of trials; because the campaign
sampler gives every (trial, leg) its own random stream, a trial's result does not depend on
the batch it is computed in (tested: batch == loop of single trials). A study is chunks of
such batches over a sweep of points, optionally sharded over all local devices.

Why not literally `vmap(trial)`: the rejection sampling inside a trial takes 2-40 % of its
draws depending on the leg and the platform, and a vmapped loop runs every trial as long as
the slowest. `run_trials` shares one work queue of candidate draws between the trials
instead (see `campaign.simulation.sample_reachable`), with the same per-trial results.
"""

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.sharding import Mesh

from ..calibration.per_leg import identify_legs
from ..calibration.verification import pose_errors_per_row
from ..campaign.measurement import PAPER_FIXED_LENGTH_M, PAPER_SPAN_M, noise_half_widths
from ..campaign.simulation import SLOTS, campaign_items, sample_reachable, scaled_pose_noise
from ..model.geometry import Geometry, as_float64, leg_parameters, perturb_geometry
from ..model.kinematics import WorkingMode
from ..numerics.cache import FEW_RUNS, SAMPLER_RUNS, SEVERAL_RUNS
from ..numerics.store import TopLevelJit, stored_jit
from .distributed import over_devices


@dataclasses.dataclass(frozen=True)
class StudySettings:
    """Settings shared by every trial of a study (static: hashable, not traced).

    Attributes:
        perturbation_m: half-width of the uniform joint-centre errors of the true platform.
        offset_perturbation_m: half-width of its uniform leg-length offsets.
        fixed_length_m: command of the fixed leg in every group (paper: 1 m).
        span_m: range of the moving legs' commands (paper: 1.2 +- 0.125 m).
        verification_poses: fresh leg-command sets per trial (paper: 30).
        capacity: largest m the compiled trial accepts (m itself is traced: one compile
            serves a whole sweep over m).
        draws_per_configuration: random draws per configuration before a campaign is given
            up (the trial is then invalid, and counted).
        max_iterations: LM iteration limit per leg.
        mode: the working mode a pose must be in.
    """

    perturbation_m: float = 0.03
    offset_perturbation_m: float = 0.01
    fixed_length_m: float = PAPER_FIXED_LENGTH_M
    span_m: tuple[float, float] = PAPER_SPAN_M
    verification_poses: int = 30
    capacity: int = 36
    draws_per_configuration: int = 256
    max_iterations: int = 30
    mode: WorkingMode = WorkingMode()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrialResults:
    """Results of a batch of trials over a list of study points: fields are `(T, P, ...)`
    for T trials and P points, except the nominal's errors, `(T,)`.

    Errors are against the true platform: parameters in metres, verification position in
    metres and orientation in radians, mean and max over the verification poses that have a
    valid FK solution under both geometries (`verification_scored` of them).
    """

    parameters_m: Array  # (T, P, 6, 6) identified [b_i, p_i]
    offsets_m: Array  # (T, P, 6) identified offsets
    param_err_rms_m: Array
    param_err_max_m: Array
    offset_err_max_m: Array
    pos_err_mean_m: Array
    pos_err_max_m: Array
    rot_err_mean_rad: Array
    rot_err_max_rad: Array
    verification_scored: Array
    nominal_pos_err_mean_m: Array
    nominal_rot_err_mean_rad: Array
    iterations: Array  # (T, 6)
    condition_number: Array  # (T, 6)
    converged: Array  # (T, 6)
    rank: Array  # (T, 6)
    campaign_complete: Array
    verification_complete: Array
    valid: Array
    leg1_history_rms_m: Array | None = None  # (T, P, max_iterations + 1) when recorded


def _sample(k_campaign, k_verify, truths, settings, campaign=True):
    """One sampler call for all of a batch's draws: (trial, leg) campaign items, each
    `capacity` configurations (when `campaign`), then one verification item per trial (free
    legs). Returns `(campaign draws or None, verification draws)`. `settings` is a
    `StudySettings` or anything with its sampling fields."""
    n = k_verify.shape[0]
    cap, v = settings.capacity, settings.verification_poses
    keys, geo, legs, lengths, need = [k_verify], [jnp.arange(n)], [jnp.full(n, -1)], [
        jnp.zeros(n)], [jnp.full(n, v)]  # fmt: skip
    if campaign:
        item_keys, item_legs, item_lengths = jax.vmap(
            lambda k: campaign_items(k, jnp.full(6, settings.fixed_length_m))
        )(k_campaign)
        keys.insert(0, item_keys.reshape(6 * n, -1))
        geo.insert(0, jnp.repeat(jnp.arange(n), 6))
        legs.insert(0, item_legs.reshape(-1))
        lengths.insert(0, item_lengths.reshape(-1))
        need.insert(0, jnp.full(6 * n, cap))
    size = max(cap, v) if campaign else v
    d = sample_reachable(
        jnp.concatenate(keys), truths, jnp.concatenate(geo), jnp.concatenate(legs),
        jnp.concatenate(lengths), jnp.concatenate(need), capacity=size,
        span=tuple(settings.span_m), max_draws=settings.draws_per_configuration * size,
        slots=SLOTS, mode=settings.mode,
    )  # fmt: skip
    verify = jax.tree.map(lambda a: a[-n:] if a.ndim == 1 else a[-n:, :v], d)
    if not campaign:
        return None, verify
    draws = jax.tree.map(lambda a: a[: 6 * n] if a.ndim == 1 else a[: 6 * n, :cap], d)
    return draws, verify


def verification_errors(ver, identified: Geometry, nominal: Geometry, mode: WorkingMode):
    """Pose errors `(n, P, V)` of each trial's identified geometries `(n, P, ...)` and
    `(n, V)` of the nominal on the verification draws `ver` `(n, V)`: FK under each geometry
    against the true poses the sampler solved, as one flat batch of `n (P + 1) V` solves
    (one FK call site for all of them; nested vmaps of the same solves compiled in twice
    the time)."""
    n, v = ver.commands.shape[:2]
    stacked = jax.tree.map(
        lambda a, b: jnp.concatenate([a, jnp.broadcast_to(b, (n, 1) + b.shape)], axis=1),
        identified,
        jax.tree.map(jnp.asarray, nominal),
    )
    p1 = stacked.base.shape[1]

    def flat(a, missing):  # (n, P + 1 or V, *core), its missing axis -> (n (P + 1) V, *core)
        a = jnp.expand_dims(a, missing)
        return jnp.broadcast_to(a, (n, p1, v) + a.shape[3:]).reshape((-1,) + a.shape[3:])

    err = pose_errors_per_row(
        flat(ver.rotation, 1), flat(ver.translation, 1),
        jax.tree.map(lambda a: flat(a, 2), stacked), flat(ver.commands, 1), mode,
    )  # fmt: skip
    err = jax.tree.map(lambda a: a.reshape(n, p1, v), err)  # (n, P + 1, V)
    return jax.tree.map(lambda a: a[:, :-1], err), jax.tree.map(lambda a: a[:, -1], err)


# A batch of trials is three programs, each compiled with the options that compile it
# fastest without making a trial's results depend on its batch:
# - the sampler and the unit noise draws (`_sample_trials`) at LLVM level 1 with jaxlib's
#   emitters (`cache.SAMPLER_RUNS`): the same bits as the default level, in 0.7-0.8x the
#   compile time (the classic emitters run its batched FK 2x slower);
# - the identification (`_identify_trials`), one flat batch of (trial, point, leg) LM
#   solves, at LLVM level 1 with the classic emitters (`cache.SEVERAL_RUNS`): the same bits
#   as at the default level, in 0.45x its compile time (0.12.6; the nested vmaps of 0.12.5
#   depended on the batch at levels 1 and 2). Chunks of 16 and 7 trials gave the bits of
#   64 at once; chunks of 5 round differently (2.5e-15 m, the same iterations and rank);
# - the verification and scores (`_score_trials`) with the classic emitters at LLVM's
#   default level (`cache.FEW_RUNS`): as fast, in 0.9x the compile time (level 0 compiles
#   them in a third of the time but runs them 3x slower: every warm study would pay).
# One program of all three compiled in 12.4 s at the default options (32 trials, one
# morning probe); these in about 3.1, 0.7 and 2.4 s (XLA's compile time grows faster
# than a program's size, and the threefry draws cost less at level 1), and run as fast.
# On a mesh of accelerators or of several processes' devices (`over_devices`' shard_map)
# the three run inside one sharded program at XLA's default options: the same trials,
# equal to one device's to rounding.
@stored_jit(static_argnames=("settings",), compiler_options=SAMPLER_RUNS)
def _sample_trials(keys, truths, settings):
    split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
    k_campaign, k_noise, k_verify = split[:, 0], split[:, 1], split[:, 2]
    # one campaign of `capacity` configurations a leg per trial: its first m rows are the
    # trial's m-configuration campaign (the sampler keeps the first valid draws in order)
    draws, ver = _sample(k_campaign, k_verify, truths, settings)
    cap = settings.capacity  # each trial's unit noise draws (its points scale them)
    unit = jax.vmap(lambda k: jax.random.uniform(k, (2, 6, cap, 3), minval=-1.0, maxval=1.0))(
        k_noise
    )
    return unit, draws, ver


# The study's LM solves run in a pool of this many slots on a CPU, each taking the next
# solve when its own is done (`identify_legs(pool=...)`): a solve takes 5.5 iterations on
# average and the slowest 30, which a vmapped loop ran for every solve
# (benchmarks/identify_pool.py). 1024 to 4096 slots give the bits of the vmapped loop (250
# trials, 19 points: 28500 solves); 512 rounds otherwise (XLA vectorises that program
# differently), 9.4e-8 m on an ill-conditioned solve.
IDENTIFY_POOL = 1024


def identify_pool() -> int | None:
    """The identification's pool: `IDENTIFY_POOL` slots on a CPU, where it was measured;
    None (one vmapped loop) on an accelerator, whose width 1024 slots may not fill (not
    measured there: no accelerator was lent to this work)."""
    return IDENTIFY_POOL if jax.default_backend() == "cpu" else None


@stored_jit(static_argnames=("settings", "record_history", "pool"),
            compiler_options=SEVERAL_RUNS)  # fmt: skip
def _identify_trials(unit, draws, nominal, ms, noises, settings, record_history,
                     pool=None):  # fmt: skip
    """Identify every trial's six legs at every point `(n, P, 6, ...)`: point p uses the
    first m_p rows of each leg's campaign, with the point's noise. One flat batch of
    `n P 6` per-leg LM solves (`identify_legs` on items of any count): nested vmaps over
    trials, points and legs batched the LM's loop three times, traced in 2.9x the time and
    compiled in 1.6x (32 trials, 19 points). The solves run in a pool of `pool` LM slots
    (`identify_pool()` in `run_trials`); None: one vmapped loop, which runs every solve as
    long as the slowest."""
    n, cap, p = unit.shape[0], settings.capacity, ms.shape[0]
    found = draws.found.reshape(n, 6)
    have = (jnp.arange(cap) < found[..., None])[..., None]
    rot = jnp.where(have[..., None], draws.rotation.reshape(n, 6, cap, 3, 3), jnp.eye(3))
    trans = jnp.where(have, draws.translation.reshape(n, 6, cap, 3), 0.0)

    def per_trial(a):  # (n, 6, ...) of each trial's legs -> (n P 6, ...) items
        a = jnp.broadcast_to(a[:, None], (n, p) + a.shape[1:])
        return a.reshape((-1,) + a.shape[3:])

    def per_point(a):  # (P,) -> (n P 6,)
        return jnp.broadcast_to(a[None, :, None], (n, p, 6)).reshape(-1)

    m = per_point(ms)
    mask = (jnp.arange(cap) < jnp.minimum(per_trial(found), m)[:, None]).astype(jnp.float64)
    noisy = jax.vmap(jax.vmap(scaled_pose_noise, (0, 0, 0, 0, None, None)))
    r, t = noisy(per_trial(unit[:, 0]), per_trial(unit[:, 1]), per_trial(rot),
                 per_trial(trans), per_point(noises[:, 0]), per_point(noises[:, 1]))  # fmt: skip
    x0 = jnp.broadcast_to(leg_parameters(nominal), (n * p, 6, 6)).reshape(-1, 6)
    fixed = jnp.full(mask.shape, settings.fixed_length_m)
    out = identify_legs(x0, r, t, mask, fixed, settings.max_iterations, record_history,
                        pool=pool)
    return jax.tree.map(lambda a: a.reshape((n, p, 6) + a.shape[1:]), out)


@stored_jit(static_argnames=("settings", "record_history"), compiler_options=FEW_RUNS)
def _score_trials(x, offsets, diag, found, ver, nominal, truths, ms, settings, record_history):
    found = found.reshape(-1, 6)
    identified = Geometry(x[..., :3], x[..., 3:], offsets, jnp.zeros_like(offsets))
    err, nominal_err = verification_errors(ver, identified, nominal, settings.mode)
    true_x = jnp.concatenate([truths.base, truths.plate], axis=-1)[:, None]  # (n, 1, 6, 6)
    dx = x - true_x
    campaign_complete = jnp.all(found[:, None, :] >= ms[None, :, None], axis=-1)  # (n, P)
    verification_complete = (ver.found >= settings.verification_poses)[:, None]
    scored = jnp.sum(err.valid, axis=-1)
    valid = (
        campaign_complete
        & verification_complete
        & (scored > 0)
        & jnp.all(diag.converged, axis=-1)
        & jnp.all(diag.rank == 6, axis=-1)
    )
    history = None
    if record_history:  # leg 1's RMS parameter error after each iteration
        h = diag.history[:, :, 0] - true_x[:, :, 0, None]
        history = jnp.sqrt(jnp.mean(h**2, axis=-1))
    return TrialResults(
        parameters_m=x,
        offsets_m=offsets,
        param_err_rms_m=jnp.sqrt(jnp.mean(dx**2, axis=(-2, -1))),
        param_err_max_m=jnp.max(jnp.abs(dx), axis=(-2, -1)),
        offset_err_max_m=jnp.max(jnp.abs(offsets - truths.offsets[:, None]), axis=-1),
        pos_err_mean_m=jnp.nanmean(err.position_m, axis=-1),
        pos_err_max_m=jnp.nanmax(err.position_m, axis=-1),
        rot_err_mean_rad=jnp.nanmean(err.rotation_rad, axis=-1),
        rot_err_max_rad=jnp.nanmax(err.rotation_rad, axis=-1),
        verification_scored=scored,
        nominal_pos_err_mean_m=jnp.nanmean(nominal_err.position_m, axis=-1),
        nominal_rot_err_mean_rad=jnp.nanmean(nominal_err.rotation_rad, axis=-1),
        iterations=diag.iterations,
        condition_number=diag.condition_number,
        converged=diag.converged,
        rank=diag.rank,
        campaign_complete=campaign_complete,
        verification_complete=jnp.broadcast_to(verification_complete, valid.shape),
        valid=valid,
        leg1_history_rms_m=history,
    )


def _truths(keys, nominal, settings):
    return jax.vmap(
        lambda k: perturb_geometry(
            jax.random.fold_in(k, 0x7275), nominal, settings.perturbation_m,
            settings.offset_perturbation_m,
        )
    )(keys)  # fmt: skip


# Random draws outside the study program as programs of their own at LLVM level 1
# (`cache.SEVERAL_RUNS`): eager, each of threefry's splits, folds and uniforms compiled at
# the default level (0.2-0.9 s each, 3 s in a cold `reproduce --quick`); at level 1 in about
# half the time, bit for bit the same draws. Inside another program, the plain jits.
_truths_program = TopLevelJit(_truths, ("settings",), SEVERAL_RUNS)
_split_program = TopLevelJit(jax.random.split, ("num",), SEVERAL_RUNS)


def split_keys(key: Array, num: int) -> Array:
    """`jax.random.split(key, num)`, the same keys, as a program of its own
    (`_split_program`)."""
    return _split_program(key, num)


@dataclasses.dataclass(frozen=True)
class StudyPoint:
    """One point of a sweep: `configurations` per leg and noise half-widths
    `(rotation_rad, position_m)` (Table II); `name` labels it in reports."""

    name: str
    configurations: int
    noise: tuple[float, float]

    @classmethod
    def of(cls, configurations: int, noise: str | tuple[float, float], name: str | None = None):
        """A point from a Table II type name or a `(rotation_rad, position_m)` pair."""
        pair = noise_half_widths(noise)
        return cls(name or f"m={configurations} noise={noise}", int(configurations), pair)


def run_trials(
    keys: Array,
    nominal: Geometry,
    points: Sequence[StudyPoint],
    *,
    settings: StudySettings = StudySettings(),
    truths: Geometry | None = None,
    record_history: bool = False,
) -> TrialResults:
    """A batch of Monte Carlo trials, one per key `(T, 2)`, each evaluated at every point.

    Trial t: the true platform is `perturb_geometry` of `nominal` (or `truths[t]` when
    given); its campaign of `settings.capacity` configurations a leg, its unit noise draws and
    its verification commands are drawn once, and point p uses the first m_p configurations
    of each leg with the noise scaled to the point's half-widths (common random numbers: the
    points differ only by what they vary). With `record_history`, `leg1_history_rms_m` holds
    leg 1's RMS parameter error after each LM iteration (Fig. 4).
    """
    points = tuple(points)
    for pt in points:
        if not 1 <= pt.configurations <= settings.capacity:
            raise ValueError(
                f"{pt.name}: configurations must be in 1..{settings.capacity}, "
                f"got {pt.configurations}"
            )
    nominal = as_float64(nominal)
    keys = jnp.asarray(keys)
    if truths is None:
        truths = _truths_program(keys, nominal, settings)
    ms = np.array([pt.configurations for pt in points])  # numpy: no eager program
    noises = np.array([pt.noise for pt in points], np.float64)
    unit, draws, ver = _sample_trials(keys, truths, settings)
    x, offsets, diag = _identify_trials(unit, draws, nominal, ms, noises, settings,
                                        record_history, identify_pool())  # fmt: skip
    return _score_trials(x, offsets, diag, draws.found, ver, nominal, truths, ms, settings,
                         record_history)  # fmt: skip


def trial(key: Array, nominal: Geometry, points: Sequence[StudyPoint], **kw) -> TrialResults:
    """One trial as a pure function of `key`: `run_trials` on a batch of one, unbatched."""
    return jax.tree.map(lambda a: a[0], run_trials(key[None], nominal, points, **kw))


# --- studies ----------------------------------------------------------------------------


def local_mesh() -> Mesh:
    """A 1-D mesh `("trials",)` over all local devices."""
    return Mesh(np.array(jax.local_devices()), ("trials",))


def run_study(
    key: Array,
    nominal: Geometry,
    points: Sequence[StudyPoint],
    trials: int,
    *,
    chunk: int = 250,
    settings: StudySettings = StudySettings(),
    mesh: Mesh | None = None,
    progress=None,
    record_history: bool = False,
) -> TrialResults:
    """`trials` trials at every point, computed in chunks of `chunk` trials (bounded
    memory). Trial i uses `split(key, trials)[i]`, so the results depend neither on `chunk`
    nor on the CPU devices of this process (to rounding: 1e-12 m, the same validity).

    With `mesh` (e.g. `local_mesh()`), each chunk's trials are sharded over the mesh's
    "trials" axis by `jax.shard_map`: every device runs its share with no communication.
    On several hosts, call `jax.distributed.initialize()` first on each, build the mesh over
    `jax.devices()` and pass it here: the same code shards over every host's devices. Such
    a mesh (or one of accelerators) runs the trials as one sharded program at XLA's default
    options (the trials' three programs each take their own options on CPU: see above).
    `progress` (e.g. a tqdm bar) advances by the trials done.
    """
    keys = split_keys(key, trials)
    devices = 1 if mesh is None else mesh.devices.size
    chunk = -(-min(chunk, trials) // devices) * devices

    def fn(k):
        return run_trials(k, nominal, points, settings=settings, record_history=record_history)

    if devices > 1:  # each device its slice of the chunk (CPU devices in turn)
        fn = over_devices(fn, mesh, own=True)
    outs = []
    for start in range(0, trials, chunk):
        part = keys[start : start + chunk]
        size = part.shape[0]
        if size < chunk:  # pad the last chunk to the compiled shape
            part = jnp.concatenate([part, jnp.repeat(part[-1:], chunk - size, axis=0)])
        outs.append(jax.tree.map(lambda a, n=size: np.asarray(a)[:n], fn(part)))
        if progress is not None:
            progress.update(size)
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


_SUMMARY_FIELDS = (
    "pos_err_mean_m",
    "rot_err_mean_rad",
    "param_err_rms_m",
    "pos_err_max_m",
    "rot_err_max_rad",
)


def stats(values) -> dict:
    """`{"mean", "median", "p5", "p95"}` of the finite `values` (None when there are none)."""
    v = np.asarray(values)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": None, "median": None, "p5": None, "p95": None}
    lo, hi = np.percentile(v, [5, 95])
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p5": float(lo),
            "p95": float(hi)}  # fmt: skip


def summarize(results: TrialResults, point: int = 0) -> dict:
    """Statistics of one point over its valid trials: for each error, `<name>` (the mean)
    and `<name>_median`, `<name>_p5`, `<name>_p95`; the trial count and the invalid trials,
    by cause (a trial may have several). Metres and radians."""
    r = jax.tree.map(lambda a: np.asarray(a), results)
    ok = r.valid[:, point]
    campaign = r.campaign_complete[:, point]
    out = {
        "trials": int(ok.size),
        "invalid": int((~ok).sum()),
        "invalid_causes": {
            "campaign_unreachable": int((~campaign).sum()),
            "verification_unreachable": int((~r.verification_complete[:, point]).sum()),
            "not_converged": int((campaign & ~r.converged[:, point].all(-1)).sum()),
            "rank_deficient": int((campaign & (r.rank[:, point] < 6).any(-1)).sum()),
        },
        "verification_poses_scored_mean": (
            float(np.mean(r.verification_scored[:, point][ok])) if ok.any() else None
        ),
    }
    for name in _SUMMARY_FIELDS:
        st = stats(getattr(r, name)[:, point][ok])
        out[name] = st["mean"]
        for k in ("median", "p5", "p95"):
            out[f"{name}_{k}"] = st[k]
    for name in ("nominal_pos_err_mean_m", "nominal_rot_err_mean_rad"):
        out[name] = stats(getattr(r, name)[ok])["mean"]
    out["iterations_median"] = float(np.median(r.iterations[:, point][ok])) if ok.any() else None
    out["condition_number_median"] = (
        float(np.median(r.condition_number[:, point][ok])) if ok.any() else None
    )
    return out
