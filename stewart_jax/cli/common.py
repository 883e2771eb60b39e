"""What the verbs share: output files and directories (never an input), reports, the clock,
reading a campaign and its frame flags."""

import time
from pathlib import Path

import numpy as np

from ..calibration.comparison import compare_models
from ..calibration.front import calibrate
from ..calibration.tolerance import check_tolerance
from ..calibration.verdict import MisfitError
from ..campaign.io.csv_files import read_campaign
from ..campaign.io.json_files import load_instrument, load_targets, load_transform
from ..campaign.io.parsing import InputError
from ..campaign.io.writing import check_output_directory
from ..campaign.measurement import PAPER_FIXED_LENGTH_M, PAPER_SPAN_M
from ..reports.build import report, report_files

OVERWRITE_HINT = "pass --overwrite to replace it"


def _output_file(path: str, inputs: list[str], overwrite: bool = False) -> Path:
    """The output file `path`, checked before any work: in an existing directory, not an
    input, and new unless `overwrite` (the one rule for every verb's outputs)."""
    out = Path(path)
    if not out.parent.is_dir():
        raise InputError(f"{out}: output directory {out.parent} does not exist")
    if out.is_dir():
        raise InputError(f"{out}: is a directory, expected a file path")
    for src in inputs:
        if Path(src).resolve() == out.resolve():
            raise InputError(f"{out}: output path is the same as the input {src}")
    if out.exists() and not overwrite:
        raise InputError(f"{out}: exists; {OVERWRITE_HINT}")
    return out


def _output_dir(path: str, files: list[str], inputs: list[str],
                overwrite: bool = False) -> Path:  # fmt: skip
    """The output directory `path` (existing, or new in an existing parent) for `files`,
    checked before any work: none of them an input, and none there already unless
    `overwrite`."""
    out = check_output_directory(path)
    for name in files:
        for src in inputs:
            if Path(src).resolve() == (out / name).resolve():
                raise InputError(f"{out / name}: output would overwrite the input {src}")
    _refuse_existing(out, files, overwrite)
    return out


def _refuse_existing(directory: Path, files, overwrite: bool, flag: str = "") -> None:
    """An `InputError` naming the first of `files` already in `directory`, unless
    `overwrite`."""
    there = [name for name in files if (directory / name).exists()]
    if there and not overwrite:
        more = f" (and {len(there) - 1} more of its files)" if len(there) > 1 else ""
        raise InputError(f"{flag}{directory / there[0]}: exists{more}, from an earlier run; "
                         f"pass --overwrite to replace them")  # fmt: skip


def _check_tolerance(args) -> None:
    """`--tolerance`, where the verb has it, two positive finite numbers (else InputError)."""
    if getattr(args, "tolerance", None) is not None:
        try:
            check_tolerance(args.tolerance)
        except ValueError as e:
            raise InputError(str(e)) from None


def _report_dir(args, kind: str, inputs: list[str]) -> Path | None:
    """The `--report` directory, checked before any work: a directory or a new one in an
    existing parent, whose files would overwrite no input and not the `--output` file."""
    if not getattr(args, "report", None):
        return None
    try:
        d = check_output_directory(args.report)
    except InputError as e:
        raise InputError(f"--report {e}") from None
    outputs = [args.output] if getattr(args, "output", None) else []
    for name in report_files(kind):
        for src in inputs + outputs:
            if Path(src).resolve() == (d / name).resolve():
                raise InputError(f"--report {d / name}: would overwrite {src}")
    _refuse_existing(d, report_files(kind), args.overwrite, "--report ")
    return d


def _write_report(args, result, directory, timings, **kw) -> None:
    """Build and write the report of `result`; its own stages are timed in it."""
    sources = {"command": "stewart-jax " + " ".join(args.argv)}
    r = report(result, directory, sources=sources, timings_s=timings, progress=True, **kw)
    print(f"wrote {directory / 'index.html'} ({len(r.figures)} figures, report.json)")


class _Clock:
    """Wall-clock seconds of named stages, in order."""

    def __init__(self):
        self.stages, self._t = {}, time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + now - self._t
        self._t = now


def _finite(x):
    """A float for JSON, or None for NaN / infinity (never written as NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _data_inputs(args) -> list[str]:
    return [p for p in (args.measurements, args.targets, args.world_to_base) if p]


def _given_transform(args):
    """`--world-to-base`, read, or None."""
    return load_transform(args.world_to_base, args.units) if args.world_to_base else None


def _check_frame_flags(args, kind: str) -> None:
    """The frame flags that contradict each other or the measurements, refused."""
    if kind == "distances" and args.measurement_frame == "world":
        raise InputError(f"--measurement-frame world: {args.measurements} holds distances, "
                         "which have no frame (a distance setup in {W} needs \"frame\": "
                         "\"world\" and --world-to-base)")  # fmt: skip
    if args.measurement_frame == "base" and args.world_to_base:
        raise InputError("--measurement-frame base and --world-to-base: the transform says the "
                         "measurements are in {W}; give one of them")  # fmt: skip


def _calibration_frame(args, kind: str) -> tuple:
    """`(transform, estimate)` for `calibrate`: the measurements are in {B} unless
    `--measurement-frame world` or `--world-to-base` says they are in {W}; then the transform
    is the file's or, without one, estimated. A `--nominal` JSON with a stored transform
    makes it the default, as `verify` does with its geometry's. Distances have no frame:
    `--world-to-base` only places a distance setup given in {W}."""
    _check_frame_flags(args, kind)
    frame = args.measurement_frame
    if kind == "distances":
        return None, False
    if args.world_to_base:
        return _given_transform(args), False
    stored = load_instrument(args.nominal, args.units).get("world_to_base") if (
        args.nominal and frame is None) else None  # fmt: skip
    if stored is not None:
        print(f"frame: {args.measurements} is in {{W}}, mapped into {{B}} by the transform "
              f"stored in {args.nominal} (--measurement-frame base if it is in {{B}}, world "
              "to estimate it anew)")  # fmt: skip
        return stored, False
    return None, frame == "world"


def _verification_frame(args, instrument: dict, kind: str) -> tuple:
    """`(transform, line)`: the {W} -> {B} transform of held-back poses or points for
    `verify`, the same for every kind, and a line saying which: `--world-to-base` when given,
    else the one stored with the geometry (its calibration data were in {W}: held-back data
    of that instrument are too), else None (the data are in {B}). `--measurement-frame
    base` says the data are in {B} whatever is stored; `--measurement-frame world` with no
    transform to use is refused. Distances have no frame (None)."""
    _check_frame_flags(args, kind)
    stored = instrument.get("world_to_base")
    frame = args.measurement_frame
    if kind == "distances":
        return None, "frame: distances have no frame; the pivot is in {B}"
    if frame == "base" or (frame is None and stored is None and not args.world_to_base):
        return None, f"frame: {args.measurements} is in {{B}}"
    if args.world_to_base:
        given = _given_transform(args)
        line = f"frame: {args.measurements} mapped into {{B}} by --world-to-base"
        if stored is not None and not all(np.allclose(a, b, rtol=0, atol=1e-12)
                                          for a, b in zip(given, stored)):  # fmt: skip
            line += f", not by the transform stored in {args.geometry}"
        return given, line
    if stored is None:
        raise InputError(f"--measurement-frame world: no {{W}} -> {{B}} transform; give "
                         f"--world-to-base ({args.geometry} stores none: its calibration data "
                         "were in {B})")  # fmt: skip
    return stored, (f"frame: {args.measurements} is in {{W}}, mapped into {{B}} by the "
                    f"transform stored in {args.geometry} (--measurement-frame base if it is "
                    "in {B})")  # fmt: skip


def _read_data(args, method: str | None, transform=None):
    """The measurements of `--measurements` (poses, or target points with `--targets`), in
    metres, mapped into {B} with `transform`; prints the rows a pose fit rejected."""
    if args.max_fit_residual is not None and not args.max_fit_residual > 0:
        raise InputError(f"--max-fit-residual: must be positive, got {args.max_fit_residual}")
    targets = load_targets(args.targets, args.units) if args.targets else None
    campaign = read_campaign(
        args.measurements, method=method, units=args.units, targets=targets,
        max_fit_residual_m=args.max_fit_residual, world_to_base=transform,
    )  # fmt: skip
    if campaign.fit_rms_m is not None:
        print(
            f"pose fits of {len(campaign.rows)} rows to {len(targets)} targets: RMS residual "
            f"median {np.median(campaign.fit_rms_m):.3g} m, max {campaign.fit_rms_m.max():.3g} m"
        )
    if campaign.rejected_rows:
        rows = ", ".join(str(r) for r in campaign.rejected_rows[:20])
        more = " ..." if len(campaign.rejected_rows) > 20 else ""
        print(
            f"rejected {len(campaign.rejected_rows)} rows with a pose-fit residual above "
            f"{args.max_fit_residual:g} m: rows {rows}{more}"
        )
    return campaign


def _fit_dict(campaign) -> dict:
    """Per-row pose-fit residuals of a target-point file, for the JSON outputs."""
    return {
        "rows": [int(r) for r in campaign.rows],
        "rms_residual_m": [_finite(v) for v in campaign.fit_rms_m],
        "rejected_rows": list(campaign.rejected_rows),
    }


def _frame_extra(cal) -> dict:
    """The geometry JSON's "world_to_base" (metres) of a calibration from data in {W}, and
    its "sessions" (each session's instrument frame to {B}) where it has them."""
    out = {}
    if cal.world_to_base is not None:
        r, t = cal.world_to_base
        out["world_to_base"] = {"matrix": np.vstack([np.c_[r, t], [0, 0, 0, 1]]).tolist(),
                                "units": "m"}  # fmt: skip
    if getattr(cal, "sessions", None):
        out["sessions"] = {label: {"matrix": e["matrix"], "units": "m"}
                           for label, e in cal.sessions.items()}  # fmt: skip
    return out


def _sessions_dict(cal) -> dict | None:
    """The summary JSON's "sessions": per label its rows, frame change (into the first
    session's frame, in {B}), standard deviations and transform to {B}."""
    if not getattr(cal, "sessions", None):
        return None
    return {label: {k: v for k, v in e.items()} for label, e in cal.sessions.items()}


# --- output-error ------------------------------------------------------------------------

KIND_TEXT = {"points": "target points", "poses": "full poses", "distances": "distances"}


def _campaign_ranges(args, nominal) -> str:
    """Fill `args.fixed_length` and `args.span` where not given: the paper's on its own
    geometry (no `--nominal`), else the paper's campaign scaled to the nominal's home-pose
    readings (`studies.platform_trials.campaign_defaults`). Returns where they came from."""
    from ..studies.platform_trials import campaign_defaults

    given = [f for f, v in (("--fixed-length", args.fixed_length), ("--span", args.span)) if v]
    if getattr(args, "home_height", None) is not None and not (
        np.isfinite(args.home_height) and args.home_height > 0
    ):
        raise InputError(f"--home-height: expected a height > 0 m, got {args.home_height}")
    if args.nominal is None and getattr(args, "home_height", None) is None:
        defaults = {"fixed_length_m": PAPER_FIXED_LENGTH_M, "span_m": list(PAPER_SPAN_M)}
        source = "the paper's (section 4.2)"
    else:
        try:
            defaults = campaign_defaults(nominal, getattr(args, "home_height", None))
        except ValueError as e:
            raise InputError(f"{args.nominal or 'nominal'}: {e}; give --home-height, or "
                             "--fixed-length and --span") from None  # fmt: skip
        source = (
            f"the paper's campaign scaled to the nominal's home pose (R = I, height "
            f"{defaults['home_height_m']:.4g} m, {defaults['home_height_source']}; mean "
            f"reading {np.mean(defaults['home_readings_m']):.4g} m)"
        )
    if args.fixed_length is None:
        args.fixed_length = defaults["fixed_length_m"]
    if args.span is None:
        args.span = list(defaults["span_m"])
    if given:
        source = f"{' and '.join(given)} given; otherwise {source}"
    if not (np.isfinite(args.fixed_length) and args.fixed_length > 0):
        raise InputError(f"--fixed-length: expected a length > 0 m, got {args.fixed_length}")
    if not (all(np.isfinite(args.span)) and 0 < args.span[0] < args.span[1]):
        raise InputError(f"--span: expected 0 < LOW < HIGH, got {args.span}")
    return (f"fixed leg {args.fixed_length:.4g} m, moving legs {args.span[0]:.4g} - "
            f"{args.span[1]:.4g} m: {source}")  # fmt: skip


def _comparison_text(comparison, leg_scale: bool) -> str:
    cv = comparison["cv_rms_m"]
    folds = comparison["geometric"].cross_validation["folds"]
    lines = [
        f"model comparison ({folds}-fold cross-validated {comparison['measure']}):",
        f"  geometric  (7 parameters a leg)  {cv['geometric']:.3e} {comparison['unit']}",
        f"  leg scale  (8 parameters a leg)  {cv['leg_scale']:.3e} {comparison['unit']}",
        f"  {comparison['verdict']}",
    ]
    written = "leg scale" if leg_scale else "geometric"
    if written != comparison["supported"]:
        hint = "add --leg-scale" if comparison["supported"] == "leg scale" else "drop --leg-scale"
        lines.append(f"  (the {written} model was written; {hint} to write the other)")
    return "\n".join(lines)


def _calibrate_or_compare(args, nominal, measurements, settings, rows=None):
    """`(calibration, comparison or None)`: with `--compare-models` both models fitted and
    cross-validated (the one `--leg-scale` names returned), else the one model; a
    `ValueError` of the data becomes the one-line input error naming the file."""
    try:
        if args.compare_models:
            comparison = compare_models(nominal, measurements, folds=args.folds or 5, **settings)
            return comparison["leg_scale" if args.leg_scale else "geometric"], comparison
        return calibrate(nominal, measurements, leg_scale=args.leg_scale, folds=args.folds,
                         **settings), None  # fmt: skip
    except ValueError as e:  # e.g. no nominal and too few configurations for the lift
        text = e.text(rows) if isinstance(e, MisfitError) else str(e)
        raise InputError(f"{args.measurements}: {text}") from None


def _comparison_dict(comparison) -> dict:
    """The summary JSON's `model_comparison` block."""
    return {
        "cross_validated_rms_m": {"geometric": comparison["cv_rms_m"]["geometric"],
                                  "leg scale": comparison["cv_rms_m"]["leg_scale"]},
        "measure": comparison["measure"],
        "unit": comparison["unit"],
        "folds": comparison["geometric"].cross_validation["folds"],
        "supported": comparison["supported"],
        "verdict": comparison["verdict"],
    }  # fmt: skip
