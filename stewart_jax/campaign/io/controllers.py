"""An identified geometry in a controller's files (`stewart-jax export`).

LinuxCNC's `genhexkins` holds the twelve joint centres as HAL parameters,
`genhexkins.base.N.x|y|z` (base joints in world coordinates) and
`genhexkins.platform.N.x|y|z` (plate joints in platform coordinates), N = 0..5 for legs
1..6, in machine units (`[TRAJ] LINEAR_UNITS`); its joints are the strut lengths
`||R a_N + t - b_N||` at the pose X Y Z A B C, `R = Rz(C) Ry(B) Rx(A)` in degrees.

The mapping, from the two models' equations (and checked against LinuxCNC in the tests): its
world frame is the calibration's base frame {B} and its platform frame is {P}, so
`base.N = b_{N+1}` and `platform.N = p_{N+1}` in machine units, X Y Z is the plate origin t
in {B} and A B C are the angles of R (`model.rotations.matrix_to_abc`); a strut length is
`||b_i - R p_i - t||`, the actual leg length. What genhexkins does not hold, each leg's
offset `Δl_i` and reading scale `s_i` (strut `= (1 + s_i) reading + Δl_i`), belongs to the
joint's settings: the home switch's joint position `HOME_OFFSET` becomes
`(1 + s) HOME_OFFSET_before + Δl`, a position scale (counts or steps per unit of strut)
`SCALE_before / (1 + s)`, where "before" is the uncalibrated configuration, in which a
joint's position was its reading; `HOME`, where a joint goes after homing, becomes the strut
length at the machine's home pose `[TRAJ] HOME`.
"""

import json
import re
from pathlib import Path

import numpy as np

from ...model.geometry import Geometry
from ...model.kinematics import _leg_vectors
from ...model.rotations import abc_to_matrix
from .parsing import InputError, _read_text
from .poses import LENGTH_UNITS

EXPORT_FORMATS = ("linuxcnc", "json", "csv")
LINUXCNC_UNITS = {"mm": "mm", "metric": "mm", "inch": "inch", "in": "inch", "imperial": "inch"}
SCALE_KEYS = ("SCALE", "INPUT_SCALE", "OUTPUT_SCALE", "STEPGEN_SCALE", "ENCODER_SCALE")
_SECTION = re.compile(r"^\s*\[([^\]]+)\]\s*$")
_ENTRY = re.compile(r"^(\s*)([A-Za-z0-9_]+)(\s*=\s*)(.*?)\s*$")
_SETP = re.compile(r"^(\s*setp\s+genhexkins\.(base|platform)\.([0-5])\.([xyz])\s+)(\S+)(.*)$")


def _g(v) -> str:
    """The shortest text that reads back as the same float64 (Python's repr)."""
    return repr(float(v))


def joint_values(geometry: Geometry, units: str) -> dict:
    """The geometry in `units`: base and platform joints `(6, 3)`, offsets `(6,)` and
    dimensionless scales `(6,)`."""
    per_unit = LENGTH_UNITS[units]
    return {
        "base": np.asarray(geometry.base, np.float64) / per_unit,
        "platform": np.asarray(geometry.plate, np.float64) / per_unit,
        "offsets": np.asarray(geometry.offsets, np.float64) / per_unit,
        "scale": np.asarray(geometry.scale, np.float64),
    }


def strut_lengths(geometry: Geometry, pose: np.ndarray, units: str) -> np.ndarray:
    """Strut lengths `(6,)` in `units` at a controller pose X Y Z A B C (`units`, degrees)."""
    per_unit = LENGTH_UNITS[units]
    rotation = abc_to_matrix(np.asarray(pose[3:], np.float64))
    v = _leg_vectors(geometry, rotation, np.asarray(pose[:3], np.float64) * per_unit)
    return np.linalg.norm(np.asarray(v), axis=-1) / per_unit


# --- a LinuxCNC machine's configuration -----------------------------------------------------


def ini_entries(text: str) -> list[tuple[int, str, str, str]]:
    """`(line index, section, key, value)` of every `KEY = VALUE` line of a LinuxCNC INI (a
    line starting with `#` or `;` is a comment; a key may repeat, as HALFILE does)."""
    entries, section = [], ""
    for k, line in enumerate(text.splitlines()):
        if line.lstrip().startswith(("#", ";")):
            continue
        if m := _SECTION.match(line):
            section = m.group(1).strip()
        elif m := _ENTRY.match(line):
            entries.append((k, section, m.group(2), m.group(4)))
    return entries


def _number(path, section, key, value) -> float:
    try:
        return float(value)
    except ValueError:
        raise InputError(f"{path}: [{section}] {key}: {value[:30]!r} is not a number") from None


def read_linuxcnc_ini(path: str | Path) -> dict:
    """What an export needs of a LinuxCNC machine's INI: its units, its home pose, the HAL file
    that sets the genhexkins joints, and each joint's HOME_OFFSET, HOME and position scales.
    Errors name the file, the section and the key."""
    path = Path(path)
    text = _read_text(path)
    entries = ini_entries(text)
    get = {(s, k): v for _, s, k, v in entries}
    if get.get(("KINS", "KINEMATICS"), "").split()[:1] != ["genhexkins"]:
        raise InputError(f"{path}: [KINS] KINEMATICS is not genhexkins (the LinuxCNC export "
                         "is for genhexkins)")  # fmt: skip
    units = get.get(("TRAJ", "LINEAR_UNITS"), "").lower()
    if units not in LINUXCNC_UNITS:
        raise InputError(f"{path}: [TRAJ] LINEAR_UNITS: {units[:20]!r} is not mm or inch")
    if get.get(("TRAJ", "COORDINATES"), "X Y Z A B C").split() != list("XYZABC"):
        raise InputError(f"{path}: [TRAJ] COORDINATES: genhexkins' pose is X Y Z A B C")
    home = get.get(("TRAJ", "HOME"), "0 0 0 0 0 0").split()
    if len(home) != 6:
        raise InputError(f"{path}: [TRAJ] HOME: {' '.join(home)[:60]!r} is not six numbers")
    home_pose = np.array([_number(path, "TRAJ", "HOME", v) for v in home])
    joints = []
    for n in range(6):
        section = f"JOINT_{n}"
        joints.append({key: _number(path, section, key, get[(section, key)])
                       for key in ("HOME_OFFSET", "HOME", *SCALE_KEYS) if (section, key) in get})
    hal = None
    for _, section, key, value in entries:
        candidate = path.parent / value
        if (section, key) == ("HAL", "HALFILE") and candidate.is_file():
            lines = candidate.read_text(errors="replace").splitlines()
            if any(_SETP.match(line) for line in lines):
                hal = candidate
    return {"path": path, "text": text, "units": LINUXCNC_UNITS[units],
            "home_pose": home_pose, "joints": joints, "hal": hal}  # fmt: skip


def joint_settings(geometry: Geometry, units: str, machine: dict | None) -> list[dict]:
    """Per joint: the leg's offset (units) and scale, and, with the machine's INI, HOME (the
    strut length at its home pose) and the new HOME_OFFSET and scales with their values
    before."""
    v = joint_values(geometry, units)
    settings = []
    for n in range(6):
        dl, s = float(v["offsets"][n]), float(v["scale"][n])
        entry = {"leg": n + 1, "offset": dl, "scale": s, "changes": {}}
        if machine is not None:
            before = machine["joints"][n]
            entry["home"] = float(strut_lengths(geometry, machine["home_pose"], units)[n])
            if "HOME_OFFSET" in before:
                entry["changes"]["HOME_OFFSET"] = (before["HOME_OFFSET"],
                                                   (1 + s) * before["HOME_OFFSET"] + dl)
            for key in SCALE_KEYS:
                if key in before:
                    entry["changes"][key] = (before[key], before[key] / (1 + s))
            entry["changes"]["HOME"] = (before.get("HOME"), entry["home"])
        settings.append(entry)
    return settings


def linuxcnc_hal(geometry: Geometry, units: str, header: str, template: str | None = None):
    """A `kinematics.hal` setting the twelve genhexkins joint centres in `units` (17
    significant digits). With `template` (the machine's HAL file), its genhexkins setp
    values are replaced and every other line kept."""
    v = joint_values(geometry, units)
    value = {(kind, n, axis): v[kind][n][a] for kind in ("base", "platform")
             for n in range(6) for a, axis in enumerate("xyz")}  # fmt: skip
    if template is None:
        lines = ["# Base joints positions in base (world) coordinates"]
        for kind in ("base", "platform"):
            if kind == "platform":
                lines += ["# Platform joints positions in platform coordinates"]
            for n in range(6):
                lines += [f"setp genhexkins.{kind}.{n}.{a} {_g(value[(kind, n, a)])}"
                          for a in "xyz"] + [""]  # fmt: skip
        return header + "\n".join(lines)
    lines, seen = [], set()
    for line in template.splitlines():
        if m := _SETP.match(line):
            key = (m.group(2), int(m.group(3)), m.group(4))
            seen.add(key)
            line = m.group(1) + _g(value[key]) + m.group(6)
        lines.append(line)
    missing = [key for key in value if key not in seen]
    if missing:
        lines += ["", "# joints the machine's file did not set (stewart-jax export)"]
        lines += [f"setp genhexkins.{k}.{n}.{a} {_g(value[(k, n, a)])}" for k, n, a in missing]
    return header + "\n".join(lines) + "\n"


def linuxcnc_ini_fragment(settings: list[dict], units: str, header: str, ini_name: str | None):
    """The `[JOINT_n]` settings the geometry implies beyond genhexkins, with the arithmetic."""
    lines = [header.rstrip("\n")]
    for entry in settings:
        n, dl, s = entry["leg"] - 1, entry["offset"], entry["scale"]
        lines += ["", f"[JOINT_{n}]",
                  f"# leg {n + 1}: strut = (1 + s) * reading + dl, s = {_g(s)}, "
                  f"dl = {_g(dl)} {units}"]  # fmt: skip
        changes = entry["changes"]
        if "HOME_OFFSET" in changes:
            old, new = changes["HOME_OFFSET"]
            lines += [f"# HOME_OFFSET = (1 + s) * HOME_OFFSET_before + dl = "
                      f"{_g(1 + s)} * {_g(old)} + {_g(dl)}  (before: {ini_name})",
                      f"HOME_OFFSET = {_g(new)}"]  # fmt: skip
        else:
            lines += ["# HOME_OFFSET = (1 + s) * HOME_OFFSET_before + dl (your value before: "
                      "the joint position at the home switch)"]  # fmt: skip
        for key in SCALE_KEYS:
            if key in changes:
                old, new = changes[key]
                lines += [f"# {key} = {key}_before / (1 + s) = {_g(old)} / {_g(1 + s)}",
                          f"{key} = {_g(new)}"]  # fmt: skip
        if not any(key in changes for key in SCALE_KEYS):
            lines += ["# a position scale (SCALE, INPUT_SCALE, ...) = its value before / "
                      f"(1 + s) = before / {_g(1 + s)}"]  # fmt: skip
        if "home" in entry:
            lines += ["# HOME = the strut length at [TRAJ] HOME under this geometry",
                      f"HOME = {_g(entry['home'])}"]  # fmt: skip
    return "\n".join(lines) + "\n"


def linuxcnc_merged_ini(machine: dict, settings: list[dict], header: str) -> str:
    """The machine's INI with each joint's changed settings (HOME_OFFSET, HOME, scales)
    replaced in place, every other line as it was."""
    lines = machine["text"].splitlines()
    for k, section, key, _ in ini_entries(machine["text"]):
        if section.startswith("JOINT_") and section[6:].isdigit() and int(section[6:]) < 6:
            change = settings[int(section[6:])]["changes"].get(key)
            if change is not None:
                m = _ENTRY.match(lines[k])
                lines[k] = f"{m.group(1)}{key}{m.group(3)}{_g(change[1])}"
    return header + "\n".join(lines) + "\n"


def linuxcnc_apply_text(files: list[str], machine: dict | None, units: str) -> str:
    """What a machine owner does with the files, and how to undo it."""
    config = machine["path"].parent if machine else "your LinuxCNC configuration directory"
    hal = machine["hal"].name if machine and machine["hal"] else "kinematics.hal"
    ini = machine["path"].name if machine else "your machine's INI"
    merged = f" The export's copy of {ini} has them merged." if machine else ""
    return f"""A calibration for LinuxCNC's genhexkins, in {units} (files: {", ".join(files)}).

Apply, with LinuxCNC stopped:
1. Back up {config}/{hal} and {config}/{ini} (e.g. copy them to *.before).
2. Copy kinematics.hal over {hal}: it sets genhexkins.base.N.x|y|z and
   genhexkins.platform.N.x|y|z (N = 0..5 for legs 1..6) to the identified joint centres.
3. Merge calibration.ini into {ini}: each [JOINT_N]'s HOME_OFFSET, HOME and position scales,
   the arithmetic beside each value.{merged}
4. Start LinuxCNC, home, and check: verify the calibration on new poses (measure, then
   `stewart-jax verify --geometry calibrated.json --measurements new.csv`); a pose you command
   should be where the instrument measures it, to the calibration's predicted error.

Undo: stop LinuxCNC and restore the two backed-up files.

Conventions: LinuxCNC's world frame is the calibration's base frame {{B}} (the frame the
calibration's measurements were mapped into) and its platform frame is {{P}}; X Y Z is the plate
origin in {{B}}, A B C rotate about the fixed x, y and z axes in that order (R = Rz(C) Ry(B) Rx(A)),
in degrees; a joint's position is its strut length.
"""


# --- other controllers ------------------------------------------------------------------------


def joints_json(geometry: Geometry, units: str, header: dict) -> str:
    """The joint centres, offsets and scales of every leg as JSON, in `units`."""
    v = joint_values(geometry, units)
    legs = [{"leg": n + 1, "base": v["base"][n].tolist(), "platform": v["platform"][n].tolist(),
             "offset": float(v["offsets"][n]), "scale": float(v["scale"][n])} for n in range(6)]
    return json.dumps(header | {"units": units, "legs": legs}, indent=2) + "\n"


JOINT_CSV_COLUMNS = ("leg", "base_x", "base_y", "base_z", "platform_x", "platform_y",
                     "platform_z", "offset", "scale")  # fmt: skip


def joints_csv(geometry: Geometry, units: str) -> str:
    """The same table as CSV, one leg a row, in `units` (the scale dimensionless)."""
    v = joint_values(geometry, units)
    lines = [",".join(JOINT_CSV_COLUMNS)]
    for n in range(6):
        row = [*v["base"][n], *v["platform"][n], v["offsets"][n], v["scale"][n]]
        lines.append(f"{n + 1}," + ",".join(_g(x) for x in row))
    return "\n".join(lines) + "\n"
