"""Calibration and verification reports: a self-contained HTML page, its PNG figures and the
JSON it was built from (`report`).

Layout: `content` (what the report says, JSON-able) -> `figures` (matplotlib, from the
content) -> `page` (the HTML, from the content); this module writes them."""

import dataclasses
import datetime
import io
import json
import os
import time
from pathlib import Path

import numpy as np

from ..calibration.output_error.front import OutputErrorCalibration
from ..calibration.results import Calibration
from ..calibration.verification import Verification
from ..campaign.io.writing import atomic_write_bytes, atomic_write_text, check_output_directory
from ..campaign.measurement import DistanceMeasurements, Measurements, PointMeasurements
from ..model.geometry import Geometry
from .content import FIGURES, RELATIVE_STD_LIMIT, calibration_content, verification_content
from .page import calibration_page, verification_page

REPORT_FILES = ("index.html", "report.json")


@dataclasses.dataclass(frozen=True)
class Report:
    """Result of `report`.

    Attributes:
        data: the report's content (what `report.json` holds): summary, verdicts, per-leg
            tables, the data of every figure, timings.
        figures: name -> matplotlib `Figure` (displayed inline in a notebook).
        html: the page.
        directory: where it was written, or None.

    Conventions:
        - Frame: As the result it reports (the calibration's or verification's frame).
        - Units: Metres, radians, dimensionless scales, seconds for timings, as labelled in the
          page.
        - Shape: No shape: `data` a JSON-ready dict, `figures` a dict of matplotlib figures.
        - Paper: Not in the paper (a report of problem 3's result).
    """

    data: dict
    figures: dict
    html: str
    directory: Path | None = None


def report_files(data_kind: str) -> tuple[str, ...]:
    """The files a report of `data_kind` ("calibration" or "verification") writes."""
    return REPORT_FILES + tuple(f"{n}.png" for n in FIGURES[data_kind])


def report(
    result: Calibration | OutputErrorCalibration | Verification,
    directory: str | os.PathLike | None = None,
    *,
    measurements: Measurements | PointMeasurements | DistanceMeasurements | None = None,
    nominal: Geometry | None = None,
    rows: np.ndarray | None = None,
    title: str | None = None,
    sources: dict | None = None,
    timings_s: dict | None = None,
    notes: list | None = None,
    std_limits: dict | None = None,
    relative_std_limit: float = RELATIVE_STD_LIMIT,
    tolerance: tuple[float, float] | None = None,
    progress: bool = False,
) -> Report:
    """A report of a calibration or a verification: summary and verdict lines, the fit's
    checks (its χ² against the stated noise and its row-order scan beside each row's residual
    size against its row number, a suspected step marked; calibrations), per-leg
    parameter tables with 95 % intervals, correlations, residual plots with the outliers'
    row numbers, the predicted pose error over a slice of the workspace (calibrations), or
    the verification errors per row, their histogram, the worst and unreachable rows
    (verifications, beside the nominal's when `verify(..., nominal=...)` was given).

    Args:
        result: a `Calibration` or `OutputErrorCalibration` (from `calibrate`), or a
            `Verification` (from `verify`).
        directory: where to write `index.html`, `report.json` and the PNGs (created if
            missing, its parent must exist; files of an earlier report are replaced), or None
            to only build them.
        measurements: a calibration's measurements (the ones it was fitted to, rows in the
            same order); needed for calibrations.
        nominal: a calibration's nominal geometry, for the nominal -> identified columns.
        rows: `(N,)` row numbers to show (the CSV's); default 1..N.
        title: the page's title.
        sources: name -> value lines for the page header (input files, command line).
        timings_s: stage -> seconds, shown with the report's own "report figures" time.
        notes: more verdict lines: strings (shown as notes) or `{"level": "warning" |
            "problem" | "note", "text": ...}`.
        std_limits: `{"m": metres, "s": scale}` std above which a parameter is flagged
            (default: the calibration's poorly-determined limits, 1 mm and 1e-3).
        relative_std_limit: flag a parameter whose std is above this fraction of its scale
            (the base or plate radius for a joint coordinate, the mean leg length for an
            offset, 1 for a reading scale).
        tolerance: `(rotation rad, position m)`: the verdict opens with whether the pose
            error (a calibration's predicted, a verification's measured; 95 %) is within it,
            and the parameter warnings follow it (`calibration.tolerance`), grouped below.
        progress: show a progress bar over the figures.
    Returns:
        `Report` with the data, the figures and the HTML.

    Conventions:
        - Frame: The result's (the calibration's or verification's frame).
        - Units: Metres, radians, dimensionless scales, seconds.
        - Shape: No shape: figures and a JSON-ready dict.
        - Paper: Not in the paper (it reports problem 3's result).
    """
    from tqdm import tqdm

    from .figures import DRAW  # matplotlib: imported when a report is made

    if directory is not None:
        directory = check_output_directory(directory)
    if isinstance(result, Verification):
        data = verification_content(result, rows=rows, tolerance=tolerance)
        page = verification_page
        default_title = f"Verification report: {data['summary']['rows']} rows"
    elif isinstance(result, Calibration | OutputErrorCalibration):
        if measurements is None:
            raise ValueError("report: a calibration report needs the measurements it was "
                             "fitted to (measurements=...)")  # fmt: skip
        data = calibration_content(result, measurements, nominal=nominal, rows=rows,
                                   std_limits=std_limits, tolerance=tolerance,
                                   relative_std_limit=relative_std_limit)  # fmt: skip
        page = calibration_page
        s = data["summary"]
        default_title = (f"Calibration report: {s['method']} method, {s['model']} model, "
                         f"{s['rows_used']} of {s['rows']} rows")  # fmt: skip
    else:
        raise ValueError(f"report: expected a calibration or a verification, got "
                         f"{type(result).__name__}")  # fmt: skip
    for n in notes or ():
        data["verdicts"].append(n if isinstance(n, dict) else {"level": "note", "text": n})
    clock = time.perf_counter()
    figs, pngs = {}, {}
    names = FIGURES[data["kind"]]
    for name in tqdm(names, desc="report", unit="figure", disable=not progress):
        fig = DRAW[name](data)
        if fig is None:
            continue
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=110)
        figs[name], pngs[f"{name}.png"] = fig, buffer.getvalue()
    timings = dict(timings_s or {})
    timings["report figures"] = time.perf_counter() - clock
    data = {
        "title": title or default_title,
        "meta": {"created": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                 "stewart_jax": data["stewart_jax_version"], **(sources or {})},
        **data,
        "timings_s": {k: float(v) for k, v in timings.items()},
        "figures": {name: f"{name}.png" for name in figs},
    }  # fmt: skip
    text = page(data)
    if directory is not None:
        directory.mkdir(exist_ok=True)
        for name, blob in pngs.items():
            atomic_write_bytes(directory / name, blob)
        atomic_write_text(directory / "report.json",
                          json.dumps(data, indent=1, allow_nan=False) + "\n")  # fmt: skip
        atomic_write_text(directory / "index.html", text)
    return Report(data=data, figures=figs, html=text, directory=directory)
