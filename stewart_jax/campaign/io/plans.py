"""Plan CSV files: the fixed leg and the six commanded leg lengths of each configuration."""

import os
from pathlib import Path

import numpy as np

from .csv_files import PLAN_COLUMNS, _check_groups
from .parsing import InputError, _read_table
from .writing import atomic_write_text

# --- plans -------------------------------------------------------------------------------


def load_plan(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a plan CSV, header `fixed_leg,l1..l6` (the measurements CSV's first columns):
    `(fixed_leg (n,), commands (n, 6))`, readings in metres, every one positive, the fixed
    reading constant within each group."""
    path = Path(path)
    row_numbers, values = _read_table(path, PLAN_COLUMNS)
    fixed, commands = values[:, 0].astype(np.int64), values[:, 1:]
    bad = np.argwhere(commands <= 0)
    if len(bad):
        r, c = bad[0]
        raise InputError(
            f"{path}: row {row_numbers[r]}, column l{c + 1}: leg reading {commands[r, c]:g} m "
            "is not positive"
        )
    _check_groups(path, row_numbers, fixed, commands)
    return fixed, commands


def save_plan(fixed_leg: np.ndarray, commands: np.ndarray, path: str | os.PathLike) -> None:
    """Write a plan CSV (the `load_plan` format), atomically, 17 significant digits."""
    commands = np.asarray(commands, np.float64)
    if not np.isfinite(commands).all():
        raise ValueError("plan contains NaN or infinite values; nothing written")
    lines = [",".join(PLAN_COLUMNS)]
    for leg, row in zip(np.asarray(fixed_leg), commands):
        lines.append(f"{int(leg)}," + ",".join(f"{v:.17g}" for v in row))
    atomic_write_text(path, "\n".join(lines) + "\n")
