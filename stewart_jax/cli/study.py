"""`stewart-jax study`: a Monte Carlo study of `calibrate` on one's platform, in processes
and resumable chunk files."""

import dataclasses
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from .._version import __version__
from ..campaign.io.json_files import geometry_to_dict, load_geometry
from ..campaign.io.parsing import InputError
from ..campaign.io.plans import load_plan
from ..campaign.io.writing import atomic_write_text
from ..campaign.measurement import noise_half_widths
from ..campaign.simulation import DEFAULT_WORKSPACE
from ..model.geometry import zhuang_roth_1993
from .common import _campaign_ranges, _output_dir

STUDY_FILES = ["study.json", "summary.json", "summary.md", "error_vs_configurations.png",
               "error_vs_noise.png"]  # fmt: skip


def _study_setup(args) -> dict:
    """Everything a study is, checked: `{"out", "nominal", "study", "points", "labels",
    "plan", "identity", "meta"}`; an `InputError` names what is wrong."""
    from ..studies.paper_trials import StudyPoint
    from ..studies.platform_trials import CalibrationStudy

    inputs = [p for p in (args.nominal, args.plan) if p]
    # a study's directory is its state: the same study resumes there, another is refused
    out = _output_dir(args.output_dir, STUDY_FILES, inputs, overwrite=True)
    nominal = load_geometry(args.nominal) if args.nominal else zhuang_roth_1993()
    chosen = (("--plan", args.plan), ("--free", args.free),
              ("--configurations", args.configurations))  # fmt: skip
    kinds = [f for f, v in chosen if v is not None]
    if len(kinds) > 1:
        raise InputError(f"{' and '.join(kinds)}: give one campaign, not several")
    if args.workspace is not None and args.free is None:
        raise InputError("--workspace needs --free N")
    for name in ("trials", "chunk", "processes", "verification_poses"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}: must be at least 1, got "
                             f"{getattr(args, name)}")  # fmt: skip
    for name in ("perturbation", "offset_perturbation"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v >= 0):
            raise InputError(f"--{name.replace('_', '-')}: expected a half-width >= 0 m, got {v}")
    scale_h = args.scale_perturbation
    if scale_h is None:
        scale_h = 1e-3 if args.leg_scale else 0.0
    if not (np.isfinite(scale_h) and 0 <= scale_h < 0.5):
        raise InputError(f"--scale-perturbation: expected a half-width in [0, 0.5), got {scale_h}")
    scales = args.noise_scale
    if not all(np.isfinite(v) and v >= 0 for v in scales) or len(set(scales)) < len(scales):
        raise InputError(f"--noise-scale: expected distinct numbers >= 0, got {scales}")
    if args.pose_noise is not None and not (
        all(np.isfinite(v) and v >= 0 for v in args.pose_noise) and max(args.pose_noise) > 0
    ):
        raise InputError(f"--pose-noise: expected two standard deviations >= 0, not both 0, "
                         f"got {args.pose_noise}")  # fmt: skip
    source = _campaign_ranges(args, nominal)
    plan = None
    if args.plan:
        plan = load_plan(args.plan)
        campaign, configurations = "plan", [len(plan[0])]
        description = f"the plan {args.plan} ({len(plan[0])} rows), measured where each true "
        description += "platform reaches them"
    elif args.free is not None:
        if args.free < 1:
            raise InputError(f"--free: must be at least 1, got {args.free}")
        campaign, configurations = "free", [args.free]
        ws = tuple(args.workspace) if args.workspace else DEFAULT_WORKSPACE
        if not all(np.isfinite(v) and v >= 0 for v in ws):
            raise InputError(f"--workspace: expected four numbers >= 0, got {list(ws)}")
        description = (
            f"{args.free} free poses in +-{ws[0]:g}, {ws[1]:g}, {ws[2]:g} m, tilt {ws[3]:g} "
            "deg around the home pose, commanded by inverse kinematics"
        )
    else:
        campaign = "fixed-leg"
        configurations = sorted(set(args.configurations or [18]))
        description = (f"the fixed-leg procedure, {', '.join(map(str, configurations))} "
                       "configurations a leg")  # fmt: skip
    study = CalibrationStudy(
        campaign=campaign, method=args.method, leg_scale=args.leg_scale,
        pose_noise=None if args.pose_noise is None else tuple(args.pose_noise),
        perturbation_m=args.perturbation, offset_perturbation_m=args.offset_perturbation,
        scale_perturbation=scale_h, fixed_length_m=float(args.fixed_length),
        span_m=(float(args.span[0]), float(args.span[1])),
        workspace=tuple(args.workspace) if args.workspace else DEFAULT_WORKSPACE,
        free_poses=args.free or 0, capacity=max(configurations) if campaign == "fixed-leg" else 1,
        verification_poses=args.verification_poses,
    )  # fmt: skip
    try:
        study.check(None if plan is None else plan[0])
        low = study.min_configurations()
        if campaign == "fixed-leg" and configurations[0] < low:
            raise ValueError(f"--configurations {configurations[0]}: the {args.method} method "
                             f"needs at least {low} a leg")  # fmt: skip
    except ValueError as e:
        raise InputError(str(e)) from None
    base = noise_half_widths(args.noise)
    points, labels = [], []
    for m in configurations:
        for k in scales:
            noise = (base[0] * k, base[1] * k)
            name = f"noise {args.noise} x{k:g}"
            if campaign == "fixed-leg":
                name = f"m={m} {name}"
            points.append(StudyPoint(name, int(m), noise))
            labels.append({"name": name, "configurations": int(m), "noise_scale": float(k)})
    identity = {
        "format": 1,
        "stewart_jax": __version__,
        "nominal": geometry_to_dict(nominal, leg_scale=True),
        "plan": None if plan is None else {"fixed_leg": plan[0].tolist(),
                                          "commands": plan[1].tolist()},  # fmt: skip
        "study": dataclasses.asdict(study),
        "points": [[pt.configurations, *pt.noise] for pt in points],
        "seed": args.seed,
    }
    meta = {
        "nominal": {"name": args.nominal or "the paper's geometry (Zhuang & Roth 1993)"},
        "method": args.method,
        "leg_scale": args.leg_scale,
        "pose_noise_weighting": None if args.pose_noise is None else list(args.pose_noise),
        "campaign": {
            "kind": campaign, "description": description, "source": source,
            "fixed_length_m": study.fixed_length_m, "span_m": list(study.span_m),
            "workspace": list(study.workspace) if campaign == "free" else None,
            "plan": args.plan,
        },  # fmt: skip
        "noise": {"type": args.noise, "half_widths": list(base), "scales": list(scales)},
        "truth": {"perturbation_m": args.perturbation,
                  "offset_perturbation_m": args.offset_perturbation,
                  "scale_perturbation": scale_h},  # fmt: skip
        "trials": args.trials,
        "seed": args.seed,
        "verification_poses": args.verification_poses,
    }
    return {"out": out, "nominal": nominal, "study": study, "points": points, "labels": labels,
            "plan": plan, "identity": json.loads(json.dumps(identity)), "meta": meta}  # fmt: skip


def _json_clean(x):
    """`x` with non-finite floats as None (JSON without NaN)."""
    if isinstance(x, dict):
        return {k: _json_clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _steady_rate(info, chunk) -> float | None:
    """Trials a second after the first round (which compiles): a longer study's rate."""
    later = info["round_s"][1:]
    if not later:
        return None
    return sum(b for b, _ in later) * chunk / sum(t for _, t in later)


def cmd_study(args) -> int:
    from ..studies.distributed import ENV_COORDINATOR, launch_local

    child = os.environ.get(ENV_COORDINATOR) is not None
    if not (np.isfinite(args.start_timeout) and args.start_timeout > 0):
        raise InputError(f"--start-timeout: expected seconds > 0, got {args.start_timeout}")
    if args.processes > 1 and args.cluster:
        raise InputError("--processes and --cluster: the cluster launcher starts the processes")
    if not (child or args.cluster):
        setup, store = _checked_study(args)
        if args.processes > 1:
            return launch_local(args.argv, args.processes, start_timeout_s=args.start_timeout)
        return _run_study(args, setup, store, False)
    # one of several processes: a failure here ends this process at once, with one line,
    # rather than waiting in JAX's exit barrier for processes that wait for it
    try:
        joined = _join(args)  # before any JAX computation
        setup, store = _checked_study(args)
        status = _run_study(args, setup, store, joined)
    except InputError as e:
        _exit_now(f"stewart-jax: error: {e}", 2)
    except BaseException:
        import traceback

        _exit_now(traceback.format_exc().rstrip(), 1)
    return status


def _join(args) -> bool:
    from ..studies.distributed import StartFailed, initialize

    try:
        return initialize(cluster=args.cluster, start_timeout_s=args.start_timeout)
    except StartFailed as e:
        raise InputError(str(e)) from None


def _checked_study(args):
    from ..studies.distributed import BlockStore

    setup = _study_setup(args)
    out = setup["out"]
    store = BlockStore(out, setup["identity"], args.chunk)
    problem = store.mismatch()
    if problem:
        raise InputError(f"{out}: holds a different study ({problem}); rerun with its "
                         "arguments to resume, or use another --output-dir")  # fmt: skip
    return setup, store


def _exit_now(line: str, status: int):
    sys.stdout.flush()
    print(line, file=sys.stderr, flush=True)
    os._exit(status)


def _run_study(args, setup, store, joined) -> int:
    from tqdm import tqdm

    from ..studies import figures as plots
    from ..studies.platform import run_calibration_study, study_summary, summary_markdown
    from ..studies.platform_trials import RESULT_FIELDS

    rank = jax.process_index()
    n_blocks = -(-args.trials // args.chunk)
    done = bar = None
    if rank == 0:
        store.open()
        done = store.done(n_blocks, RESULT_FIELDS)
        bar = tqdm(total=args.trials, initial=min(int(done.sum()) * args.chunk, args.trials),
                   unit="trial", desc="study", disable=None)  # fmt: skip

    def progress(blocks):
        bar.update(min(blocks * args.chunk, args.trials - bar.n))

    started = time.time()
    t0 = time.perf_counter()
    info = run_calibration_study(
        jax.random.PRNGKey(args.seed), setup["nominal"], setup["points"], args.trials,
        setup["study"], plan=setup["plan"], block=args.chunk, store=store, done=done,
        progress=progress if rank == 0 else None,
    )  # fmt: skip
    elapsed = time.perf_counter() - t0
    if rank != 0:
        return 0
    bar.close()
    computed = min(info["blocks_computed"] * args.chunk, args.trials)
    summary = dict(setup["meta"])
    summary["points"] = study_summary(info["results"], setup["points"], setup["labels"])
    out = setup["out"]
    with tempfile.TemporaryDirectory(dir=out) as tmp:  # figures: written, then renamed
        figures = plots.study_figures(summary, tmp)
        for name in figures:
            os.replace(Path(tmp) / name, out / name)
    summary["figures"] = figures
    devices = jax.devices()
    summary["run"] = {
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "elapsed_s": elapsed,
        "processes": jax.process_count(),
        "devices": len(devices),
        "local_devices": jax.local_device_count(),
        "platform": devices[0].platform,
        "device_kind": devices[0].device_kind,
        "distributed": joined,
        "chunk_trials": args.chunk,
        "chunks": n_blocks,
        "chunks_on_disk_at_start": info["blocks_on_disk"],
        "chunks_computed": info["blocks_computed"],
        "trials_computed": computed,
        "trials_per_s": computed / elapsed if computed and elapsed > 0 else None,
        # after the first round (which compiles): the rate a longer study runs at
        "first_round_s": info["round_s"][0][1] if info["round_s"] else None,
        "steady_trials_per_s": _steady_rate(info, args.chunk),
        "jax": jax.__version__,
        "stewart_jax": __version__,
        "command": "stewart-jax " + " ".join(args.argv),
    }
    summary = _json_clean(summary)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    atomic_write_text(out / "summary.md", summary_markdown(summary))
    if info["blocks_on_disk"]:
        print(f"resumed: {info['blocks_on_disk']} of {n_blocks} chunks were on disk")
    for p in summary["points"]:
        pos = p["pos_err_mean_m"]
        text = "no valid trial" if pos["mean"] is None else (
            f"position error {pos['mean']:.3g} m (5-95 %: {pos['p5']:.3g} - "
            f"{pos['p95']:.3g})")  # fmt: skip
        print(f"{p['name']}: {text}, {p['valid']} of {p['trials']} trials valid")
    rate = summary["run"]["trials_per_s"]
    print(f"{summary['campaign']['source']}")
    print(f"wrote summary.json, summary.md{''.join(', ' + f for f in figures)} in {out}/ "
          f"({elapsed:.1f} s, {jax.process_count()} process(es), {len(devices)} device(s)"
          + (f", {rate:.1f} trials/s" if rate else "") + ")")
    return 0
