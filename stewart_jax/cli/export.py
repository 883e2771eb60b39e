"""`stewart-jax export`: an identified geometry in a controller's files: LinuxCNC genhexkins
(`kinematics.hal`, the joints' INI settings, how to apply and undo them), or the joint
coordinates as JSON or CSV for other controllers."""

import json
from pathlib import Path

from .._version import __version__
from ..calibration.tolerance import fit_for_purpose
from ..campaign.io.controllers import (
    joint_settings,
    joints_csv,
    joints_json,
    linuxcnc_apply_text,
    linuxcnc_hal,
    linuxcnc_ini_fragment,
    linuxcnc_merged_ini,
    read_linuxcnc_ini,
)
from ..campaign.io.json_files import load_geometry
from ..campaign.io.parsing import InputError, _read_text
from ..campaign.io.writing import atomic_write_text
from .common import _check_tolerance, _output_dir


def _files(args, geometry, machine, units) -> dict[str, str]:
    source = f"stewart-jax {__version__} export of {args.geometry}"
    if args.format == "json":
        return {"joints.json": joints_json(geometry, units, {"source": source})}
    if args.format == "csv":
        return {"joints.csv": joints_csv(geometry, units)}
    header = f"# {source}, in {units}\n"
    settings = joint_settings(geometry, units, machine)
    template = machine["hal"].read_text() if machine and machine["hal"] else None
    files = {"kinematics.hal": linuxcnc_hal(geometry, units, header, template),
             "calibration.ini": linuxcnc_ini_fragment(
                 settings, units, header, machine["path"].name if machine else None)}  # fmt: skip
    if machine:
        files[machine["path"].name] = linuxcnc_merged_ini(machine, settings, header)
    files["APPLY.txt"] = linuxcnc_apply_text(list(files), machine, units)
    return files


def _fit(args) -> dict | None:
    """The tolerance's verdict on the calibration's predicted pose error (its JSON's)."""
    if args.tolerance is None:
        return None
    _check_tolerance(args)
    diagnostics = json.loads(_read_text(Path(args.geometry))).get("diagnostics") or {}
    if "predicted_error_at_measured_readings" in diagnostics:  # an output-error calibration
        p = diagnostics["predicted_error_at_measured_readings"]
        what = "pose" if "rot_p95_rad" in p else "position"  # full poses, or points/distances
        return fit_for_purpose(p.get("p95"), p.get("rot_p95_rad"), args.tolerance,
                               f"predicted {what} error over the measured workspace")
    p = diagnostics.get("predicted_pose_error_at_measured_commands") or {}
    return fit_for_purpose(p.get("pos_err_p95_m"), p.get("rot_err_p95_rad"), args.tolerance,
                           "predicted pose error over the measured workspace")  # fmt: skip


def cmd_export(args) -> int:
    if args.ini and args.format != "linuxcnc":
        raise InputError("--ini: only with --format linuxcnc")
    machine = read_linuxcnc_ini(args.ini) if args.ini else None
    units = args.units or (machine["units"] if machine else "mm" if args.format == "linuxcnc"
                           else "m")  # fmt: skip
    if machine and units != machine["units"]:
        raise InputError(f"--units {units}: {args.ini} says [TRAJ] LINEAR_UNITS "
                         f"{machine['units']}")  # fmt: skip
    inputs = [args.geometry] + ([args.ini] if args.ini else [])
    if machine and machine["hal"]:
        inputs.append(str(machine["hal"]))
    geometry = load_geometry(args.geometry)
    fit = _fit(args)
    files = _files(args, geometry, machine, units)
    if fit is not None and "APPLY.txt" in files:
        files["APPLY.txt"] = f"{fit['text']}\n\n" + files["APPLY.txt"]
    out = _output_dir(args.output_dir, list(files), inputs, args.overwrite)
    out.mkdir(exist_ok=True)
    for name, text in files.items():
        atomic_write_text(out / name, text)
    print(f"export ({args.format}, {units}) of {args.geometry}:")
    if fit is not None:
        print(f"  {fit['text']}")
    for name in files:
        print(f"  {Path(out) / name}")
    if args.format == "linuxcnc":
        print(f"apply: see {Path(out) / 'APPLY.txt'}")
    return 0
