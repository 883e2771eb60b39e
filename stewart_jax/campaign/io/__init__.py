"""The campaign's files; every problem raises `InputError` naming the file and the row, column
or leg, and every output is written atomically.

- `parsing`: `InputError`, numbers, units, JSON objects and CSV tables, checked as read.
- `json_files`: geometry, instrument, targets, {W} -> {B} transform, distance setup.
- `csv_files`: pose, point and distance campaigns.
- `plans`: plan CSV files.
- `writing`: atomic writes and the output directory.
"""

from .csv_files import load_measurements as load_measurements
from .csv_files import save_measurements as save_measurements
from .json_files import load_geometry as load_geometry
from .json_files import save_geometry as save_geometry
from .parsing import InputError as InputError
from .plans import load_plan as load_plan
from .plans import save_plan as save_plan
