"""The `stewart-jax` command line: the parser and `main`. It only wires.

Bad input exits with status 2 and one line on stderr naming the file and the row, column or
leg; nothing is written then, and no input is ever overwritten."""

import argparse
import logging
import os
import sys

from .._version import __version__
from ..calibration.front import METHODS
from ..calibration.outliers import MAX_REJECT_FRACTION
from ..campaign.frames import FRAMES
from ..campaign.io.controllers import EXPORT_FORMATS
from ..campaign.io.parsing import UNITS, InputError
from ..campaign.io.poses import LENGTH_UNITS, POSE_FORMATS
from ..campaign.measurement import NOISE_TYPES
from ..campaign.simulation import DEFAULT_WORKSPACE
from ..numerics.cache import (
    CompilationWatch,
    describe_compilation,
    report_never_hits_once,
    use_compilation_cache,
)
from ..numerics.lm import LOSSES
from ..numerics.threads import one_blas_thread
from ..planning.constraints import DesignConstraints
from ..planning.objectives import DESIGN_METHODS, OBJECTIVES
from ..studies.distributed import ENV_COORDINATOR, START_TIMEOUT_S
from .calibrate import cmd_calibrate
from .compensate import cmd_compensate
from .design import cmd_design
from .example import cmd_example
from .export import cmd_export
from .reproduce import cmd_reproduce
from .simulate import cmd_simulate
from .study import cmd_study
from .verify import cmd_verify


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage as well)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _data_arguments(p) -> None:
    p.add_argument("--targets", help="targets JSON: the measurements are target points")
    p.add_argument("--units", default="m", choices=list(UNITS),
                   help="lengths in the input files (outputs are in metres)")  # fmt: skip
    p.add_argument("--world-to-base", help="transform JSON {W} -> {B}: the poses or points are "
                   "in {W} (a distance setup's \"frame\": \"world\" too)")
    p.add_argument("--measurement-frame", choices=list(FRAMES),
                   help="the poses' or points' frame: base ({B}, the default without "
                   "--world-to-base) or world ({W}: --world-to-base maps it; calibrate "
                   "estimates the transform without one, verify uses the geometry's)")  # fmt: skip
    p.add_argument("--max-fit-residual", type=float, metavar="M",
                   help="reject rows whose pose-fit RMS residual exceeds this, m")  # fmt: skip


def _overwrite_argument(p) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help="replace outputs an earlier run left (without it, an existing output "
                   "is refused; inputs are never overwritten)")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="stewart-jax",
        description="Kinematic calibration of Stewart platforms (Zhuang & Roth 1993) in JAX.",
    )
    parser.add_argument("--version", action="version", version=f"stewart-jax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("calibrate", help="identify the geometry from measured configurations")
    p.add_argument(
        "--nominal",
        help="nominal geometry JSON (a start of the LM; optional when the data allow a "
        "closed-form start)",
    )
    p.add_argument("--measurements", required=True, help="measurements CSV")
    p.add_argument("--output", required=True, help="identified geometry JSON to write")
    p.add_argument("--method", default=None, choices=list(METHODS),
                   help="output-error: measured minus FK-predicted poses, target points or "
                   "distances (the default for full poses with --nominal); joint: every row "
                   "constrains every leg through its leg-length residuals (the default "
                   "otherwise); per-leg: the paper's eq. (7)-(10)")  # fmt: skip
    p.add_argument(
        "--pose-noise",
        type=float,
        nargs=2,
        metavar=("ROT_RAD", "POS_M"),
        help="device pose noise, standard deviations per axis: weight the residuals",
    )
    p.add_argument("--max-iterations", type=int, default=100,
                   help="LM iteration limit a leg")
    p.add_argument("--leg-scale", action="store_true",
                   help="identify each leg's reading scale s_i too: actual length "
                   "(1 + s_i) l_i0 + dl_i, 8 parameters a leg (joint method)")  # fmt: skip
    p.add_argument("--compare-models", action="store_true",
                   help="fit the geometric and the leg-scale model, print their "
                   "cross-validated residuals and which one the data support")  # fmt: skip
    p.add_argument("--loss", default="linear", choices=list(LOSSES),
                   help="robust loss (refit from the least-squares solution)")  # fmt: skip
    p.add_argument("--f-scale", type=float, metavar="M",
                   help="robust loss soft margin, m of leg residual (default: from the "
                   "residuals' robust scale)")  # fmt: skip
    p.add_argument("--outlier-threshold", type=float, default=5.0, metavar="K",
                   help="name rows with a leg residual beyond K robust standard deviations")
    p.add_argument("--reject-outliers", action="store_true",
                   help="refit without the suspected outliers (at most "
                   f"{100 * MAX_REJECT_FRACTION:.0f} %% of the rows)")  # fmt: skip
    p.add_argument("--folds", type=int, default=5,
                   help="k-fold cross-validated error of held-out rows: the RMS leg residual "
                   "(joint, per-leg) or measured-quantity error (output-error); 0: skip")
    p.add_argument("--distance-setup", metavar="JSON",
                   help="distance instrument setup (pivot in {B}, tool point in {P}) for a "
                   "distance file fixed_leg,l1..l6,d (--method output-error)")  # fmt: skip
    p.add_argument("--estimate-targets", action="store_true",
                   help="output-error: estimate the targets (or the pivot and tool point) "
                   "too; the file's values are first guesses")  # fmt: skip
    p.add_argument("--report", metavar="DIR",
                   help="write an HTML report (DIR/index.html, its PNG figures and "
                   "report.json) of the calibration")  # fmt: skip
    p.add_argument("--tolerance", type=float, nargs=2, metavar=("ROT_RAD", "POS_M"),
                   help="the machine's pose tolerance (orientation, position): is the "
                   "predicted pose error (95 %%) within it? The parameter warnings then follow "
                   "it")  # fmt: skip
    p.add_argument("--point-noise", type=float, metavar="M",
                   help="target points: the tracker's noise, standard deviation per "
                   "coordinate, m (default: a \"noise\" in the targets JSON, else "
                   "estimated from the fit): the fit's chi2 is tested against it")  # fmt: skip
    p.add_argument("--distance-noise", type=float, metavar="M",
                   help="distances: the instrument's noise, standard deviation, m (default: "
                   "a \"noise\" in the distance setup JSON, else estimated from the "
                   "fit): the fit's chi2 is tested against it")  # fmt: skip
    p.add_argument("--sessions", choices=["auto"],
                   help="auto: where the row-order test finds the instrument moved (a step "
                   "from some row on), calibrate with a session from that row on, as a "
                   "session column would (marked detected in the JSON)")  # fmt: skip
    p.add_argument("--strict", action="store_true",
                   help="exit with status 3, after writing the outputs, when any check of "
                   "the fit fails (chi2, the row order, the prediction against the "
                   "cross-validation, a fold that did not converge)")  # fmt: skip
    _data_arguments(p)
    _overwrite_argument(p)
    p.set_defaults(run=cmd_calibrate)

    p = sub.add_parser("verify", help="score a calibration on held-back measured configurations")
    p.add_argument("--geometry", required=True, help="calibrated geometry JSON")
    p.add_argument("--measurements", required=True,
                   help="measurements CSV (poses, points or distances)")
    p.add_argument("--output", help="JSON report to write (per row and summarised)")
    p.add_argument("--instrument-noise", type=float, nargs="+", metavar="STD",
                   help="the instrument's noise, standard deviation per axis, as its data "
                   "sheet gives it: POS_M (points, distances) or ROT_RAD POS_M (poses); "
                   "default: what the calibration estimated from its fit")  # fmt: skip
    p.add_argument("--distance-setup", metavar="JSON",
                   help="distance instrument setup, for a distance file (default: the "
                   "geometry JSON's pivot and tool)")  # fmt: skip
    p.add_argument("--nominal", metavar="JSON",
                   help="nominal geometry JSON, scored beside the calibrated one")
    p.add_argument("--report", metavar="DIR",
                   help="write an HTML report (DIR/index.html, its PNG figures and "
                   "report.json) of the verification")  # fmt: skip
    p.add_argument("--tolerance", type=float, nargs=2, metavar=("ROT_RAD", "POS_M"),
                   help="the machine's pose tolerance (orientation, position): is the "
                   "measured error (95 %%) within it?")  # fmt: skip
    p.add_argument("--session", metavar="LABEL",
                   help="the rows were measured in this session of the calibration: mapped "
                   "into {B} by its stored transform (a session column maps each row by its "
                   "own)")  # fmt: skip
    p.add_argument("--estimate-frame", action="store_true",
                   help="the instrument may have moved: fit the frame change of these rows "
                   "(cross-fitted, 5 folds) and score them after it")  # fmt: skip
    _data_arguments(p)
    _overwrite_argument(p)
    p.set_defaults(run=cmd_verify)

    p = sub.add_parser("compensate", help="leg commands for desired poses under a calibration "
                       "(problem 4), checked")  # fmt: skip
    p.add_argument("--geometry", required=True, help="calibrated geometry JSON")
    p.add_argument("--poses", required=True,
                   help="desired poses CSV: x,y,z,qw,qx,qy,qz (the measurement CSV's pose "
                   "columns), X,Y,Z,A,B,C (LinuxCNC's, degrees) or X,Y,Z,U,V,W (a PI "
                   "hexapod's, degrees)")  # fmt: skip
    p.add_argument("--pose-format", default="auto", choices=list(POSE_FORMATS),
                   help="the poses' columns (auto: from the header)")
    p.add_argument("--units", default="m", choices=list(LENGTH_UNITS),
                   help="lengths in the poses, the stroke and the commands")
    p.add_argument("--world-to-base", help="transform JSON {W} -> {B}: the poses are in {W}")
    p.add_argument("--stroke", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="the legs' reading range, in --units: commands outside are flagged")
    p.add_argument("--joint-angle", type=float, default=90.0,
                   help="ball-joint cone limit of the working mode, deg")
    p.add_argument("--max-tilt", type=float, default=45.0,
                   help="plate tilt limit of the working mode, deg")
    p.add_argument("--output", help="leg commands CSV to write (readings and struts)")
    p.add_argument("--controller-geometry",
                   help="the geometry JSON a controller's own kinematics hold (e.g. the "
                   "factory nominal): with --output-poses, the poses to command it")  # fmt: skip
    p.add_argument("--output-poses",
                   help="corrected poses CSV to write (the poses file's columns and units): "
                   "commanded through the controller's own model, they give the legs the "
                   "calibrated machine needs for the desired poses")  # fmt: skip
    _overwrite_argument(p)
    p.set_defaults(run=cmd_compensate)

    p = sub.add_parser("export", help="write a calibration in a controller's files "
                       "(LinuxCNC genhexkins, or JSON / CSV joint coordinates)")  # fmt: skip
    p.add_argument("--geometry", required=True, help="calibrated geometry JSON")
    p.add_argument("--format", default="linuxcnc", choices=list(EXPORT_FORMATS),
                   help="linuxcnc: kinematics.hal, calibration.ini, APPLY.txt; json or csv: "
                   "the joint coordinates, offsets and scales")  # fmt: skip
    p.add_argument("--ini", metavar="INI",
                   help="the LinuxCNC machine's INI (its units, home pose, joint settings and "
                   "kinematics HAL file): the export updates copies of them")  # fmt: skip
    p.add_argument("--units", choices=list(LENGTH_UNITS),
                   help="lengths in the files (default: the INI's, else mm for linuxcnc and m "
                   "otherwise)")  # fmt: skip
    p.add_argument("--tolerance", type=float, nargs=2, metavar=("ROT_RAD", "POS_M"),
                   help="the machine's pose tolerance (orientation, position): is the "
                   "calibration's predicted pose error (95 %%) within it?")  # fmt: skip
    p.add_argument("--output-dir", required=True, help="directory to write the files into")
    _overwrite_argument(p)
    p.set_defaults(run=cmd_export)

    p = sub.add_parser("simulate", help="simulate a fixed-leg measurement campaign")
    p.add_argument("--output-dir", required=True, help="directory for the three files")
    p.add_argument("--nominal", help="nominal geometry JSON (default: the paper's)")
    p.add_argument("--noise", default="none", choices=list(NOISE_TYPES), help="Table II type")
    p.add_argument("--configurations", type=int, default=18, help="configurations per leg")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the true platform and the campaign")
    p.add_argument("--perturbation", type=float, default=0.03, help="joint error half-width, m")
    p.add_argument("--offset-perturbation", type=float, default=0.01, help="offset half-width, m")
    p.add_argument("--scale-perturbation", type=float, default=0.0, metavar="H",
                   help="true reading scale errors drawn in +-H (dimensionless, e.g. 0.005)")
    p.add_argument("--free", type=int, metavar="N",
                   help="a free-pose campaign: N poses in the workspace, commanded by IK "
                   "(fixed_leg 0), instead of the fixed-leg procedure")  # fmt: skip
    p.add_argument("--workspace", type=float, nargs=4, metavar=("DX", "DY", "DZ", "TILT_DEG"),
                   help="free poses: +-DX, DY, DZ m around the home pose, tilt up to TILT_DEG "
                   f"(default {' '.join(f'{v:g}' for v in DEFAULT_WORKSPACE)})")  # fmt: skip
    p.add_argument("--fixed-length", type=float, metavar="L",
                   help="fixed leg's command, m (default: the paper's 1 m on its geometry, "
                   "else from the nominal's home pose)")  # fmt: skip
    p.add_argument("--span", type=float, nargs=2, metavar=("LOW", "HIGH"),
                   help="moving legs' commands, m (default: the paper's, or from the nominal)")
    p.add_argument("--home-height", type=float, metavar="H",
                   help="home pose height of the nominal, m, for those defaults")
    p.add_argument(
        "--plan", help="plan CSV (stewart-jax design): measure these configurations instead"
    )
    p.add_argument("--truth", help="true geometry JSON to measure (default: a perturbed nominal)")
    p.add_argument("--targets", help="targets JSON: write target points as a tracker would")
    p.add_argument("--distance-setup", metavar="JSON",
                   help="distance instrument setup JSON: write one distance a row")
    p.add_argument("--tracker-noise", type=float,
                   help="instrument noise, m (std): per point coordinate, or per distance")
    p.add_argument("--world-to-base", help="transform JSON {W} -> {B}: where the tracker is "
                   "(points, poses and a distance pivot are written in {W})")
    p.add_argument("--sessions", type=int, default=1, metavar="N",
                   help="measure the rows in N sessions (consecutive blocks), the instrument "
                   "moved between them: a session column, the moves in sessions.json")
    p.add_argument("--station-move", type=float, nargs=2, default=[2.0, 37.0],
                   metavar=("DEG", "MM"),
                   help="each move between sessions: a rotation of DEG degrees and a shift "
                   "of MM millimetres, random directions (default 2 37)")  # fmt: skip
    p.add_argument("--units", default="m", choices=list(UNITS), help="lengths in the files")
    _overwrite_argument(p)
    p.set_defaults(run=cmd_simulate)

    p = sub.add_parser("design", help="design the calibration configurations (a plan CSV)")
    p.add_argument("--nominal", help="nominal geometry JSON (default: the paper's)")
    p.add_argument(
        "--configurations", type=int, required=True,
        help="configurations per leg group (per-leg), or 6 M free ones (joint)",
    )  # fmt: skip
    p.add_argument("--method", default="per-leg", choices=list(DESIGN_METHODS),
                   help="the identification the plan feeds: per-leg (six fixed-leg groups) "
                   "or joint (free rows)")  # fmt: skip
    p.add_argument("--objective", default="a-opt", choices=list(OBJECTIVES),
                   help="what the design minimises (a-opt: predicted RMS parameter "
                   "error)")  # fmt: skip
    p.add_argument("--stroke", type=float, nargs=2, metavar=("MIN", "MAX"),
                   default=DesignConstraints().stroke, help="leg stroke, m")  # fmt: skip
    p.add_argument("--joint-angle", type=float, default=80.0, help="ball-joint cone limit, deg")
    p.add_argument("--max-tilt", type=float, default=45.0, help="plate tilt limit, deg")
    p.add_argument("--max-condition", type=float, default=DesignConstraints().max_fk_condition,
                   help="FK Jacobian condition number limit")  # fmt: skip
    p.add_argument("--margin", type=float, default=DesignConstraints().robust_m,
                   help="margin, m: every planned configuration stays valid on platforms "
                   "whose joints and offsets are anywhere within +-M of the nominal")  # fmt: skip
    p.add_argument("--restarts", type=int, default=8,
                   help="random feasible starts, optimised at once")
    p.add_argument("--steps", type=int, default=300,
                   help="Adam steps a restart")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the starts")
    p.add_argument("--output", required=True, help="plan CSV to write")
    _overwrite_argument(p)
    p.set_defaults(run=cmd_design)

    p = sub.add_parser("study", help="Monte Carlo study of calibrating your platform "
                       "(resumable; multi-process)")  # fmt: skip
    p.add_argument("--nominal", help="nominal geometry JSON (default: the paper's)")
    p.add_argument("--plan", help="plan CSV: study this campaign (rows the truth cannot reach "
                   "are left out, trial by trial)")  # fmt: skip
    p.add_argument("--configurations", type=int, nargs="+", metavar="M",
                   help="fixed-leg campaign, configurations a leg, a point each (default 18)")
    p.add_argument("--free", type=int, metavar="N", help="free-pose campaign of N poses")
    p.add_argument("--workspace", type=float, nargs=4, metavar=("DX", "DY", "DZ", "TILT_DEG"),
                   help=f"free poses around the home pose (default {DEFAULT_WORKSPACE})")
    p.add_argument("--noise", required=True, choices=list(NOISE_TYPES), help="Table II type")
    p.add_argument("--noise-scale", type=float, nargs="+", default=[1.0], metavar="K",
                   help="noise multipliers, a point each (default 1)")
    p.add_argument("--pose-noise", type=float, nargs=2, metavar=("ROT_RAD", "POS_M"),
                   help="weight the joint fit by this device noise (std), as calibrate does")
    p.add_argument("--method", default="joint", choices=["joint", "per-leg"],
                   help="the identification each trial runs, as calibrate --method")
    p.add_argument("--leg-scale", action="store_true",
                   help="identify the reading scales (8 parameters a leg, joint method)")
    p.add_argument("--fixed-length", type=float, metavar="L",
                   help="fixed leg's command, m (default: from the nominal, see --home-height)")
    p.add_argument("--span", type=float, nargs=2, metavar=("LOW", "HIGH"),
                   help="moving legs' commands, m (default: from the nominal)")
    p.add_argument("--home-height", type=float, metavar="H",
                   help="home pose height of the nominal, m, for the defaults of --fixed-length "
                   "and --span")  # fmt: skip
    p.add_argument("--perturbation", type=float, default=0.03, help="joint error half-width, m")
    p.add_argument("--offset-perturbation", type=float, default=0.01,
                   help="offset half-width, m")
    p.add_argument("--scale-perturbation", type=float, metavar="H",
                   help="reading scale error half-width (default 0.001 with --leg-scale, else 0)")
    p.add_argument("--verification-poses", type=int, default=30, help="fresh poses a trial")
    p.add_argument("--trials", type=int, required=True, help="trials a point")
    p.add_argument("--output-dir", required=True,
                   help="directory for the results; rerun with the same arguments to resume")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the study (trial i uses fold_in(key, i))")
    p.add_argument("--chunk", type=int, default=64,
                   help="trials a chunk file (one device's share of a round; default 64)")
    p.add_argument("--processes", type=int, default=1,
                   help="local processes, joined on 127.0.0.1 (JAX distributed)")
    p.add_argument("--cluster", action="store_true",
                   help="join the processes a cluster launcher (srun) started")
    p.add_argument("--start-timeout", type=float, default=START_TIMEOUT_S, metavar="S",
                   help="seconds a process may take to join the others (--processes, "
                   f"--cluster) before the study stops with one line saying where it waited "
                   f"(default {START_TIMEOUT_S:g})")  # fmt: skip
    p.set_defaults(run=cmd_study)

    p = sub.add_parser("reproduce", help="the paper's simulation study on its geometry")
    p.add_argument("--output-dir", default="reproduce_output",
                   help="directory to write into (created if its parent exists)")
    p.add_argument("--trials", type=int, help="trials per point (default 1000; --quick 32)")
    p.add_argument("--quick", action="store_true", help="a small, fast run (for tests)")
    p.add_argument("--seed", type=int, default=1993,
                   help="random seed of the study")
    _overwrite_argument(p)
    p.set_defaults(run=cmd_reproduce)

    p = sub.add_parser("example", help="write the shipped example data set (a first calibration)")
    p.add_argument("--output-dir", default="stewart_jax_example",
                   help="directory to write into (created if its parent exists)")  # fmt: skip
    _overwrite_argument(p)
    p.set_defaults(run=cmd_example)
    for p in sub.choices.values():
        p.add_argument("--verbose", action="store_true",
                       help="say on stderr what the caches did: programs loaded from the "
                       "exported-program store (and of them, those loaded as compiled "
                       "executables), executables from the compilation cache, "
                       "programs compiled and functions traced, with their times")  # fmt: skip
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    watch = CompilationWatch(use_compilation_cache())
    try:
        with one_blas_thread():  # (numerics/threads.py)
            code = args.run(args)
    except InputError as e:
        print(f"stewart-jax: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `stewart-jax verify ... | head`: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    summary = watch.summary()
    note = report_never_hits_once(watch, summary)
    if note:
        print(f"stewart-jax: {note}", file=sys.stderr)
    if args.verbose:
        print(f"stewart-jax: {describe_compilation(summary)}", file=sys.stderr)
    return code


def run() -> None:
    """The `stewart-jax` console script and `python -m stewart_jax`: `main`, then the
    process ends at once (`os._exit`, after flushing stdout, stderr and logging): Python's
    finalisation of JAX's and XLA's objects (executables, thread pools, the client) takes
    0.3 s of a 1 s warm `calibrate` and does nothing a finished command needs, since
    every output was written and closed before `main` returned. A process joined to
    others (the study's processes, `jax.distributed`) ends as usual, so that it leaves
    its peers in order, and so does one run under a profiler or a coverage tracer (their
    reports are written at exit). `main` itself, as tests and scripts call it, returns."""
    code = main()
    if _joined_to_others() or sys.gettrace() is not None or sys.getprofile() is not None:
        raise SystemExit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:  # (None: started with the descriptor closed)
                stream.flush()
        except (OSError, ValueError):  # a closed pipe (`| head`), a closed stream
            pass
    logging.shutdown()
    os._exit(int(code or 0))


def _joined_to_others() -> bool:
    """Whether this process is one of several (launched as the study's processes, or
    joined by `jax.distributed`)."""
    if os.environ.get(ENV_COORDINATOR):
        return True
    distributed = sys.modules.get("jax._src.distributed")
    state = getattr(distributed, "global_state", None)
    return getattr(state, "client", None) is not None or getattr(state, "service",
                                                                   None) is not None


if __name__ == "__main__":
    run()
