"""A measurement campaign: data, simulation, instruments, frames and files; above `model`.

- `measurement`: the data model (poses, tracker points, distances) and Table II's noise.
- `simulation`: simulated campaigns (fixed-leg, free poses) and pose noise.
- `tracker`: poses from target points (absolute orientation).
- `frames`: the {W} -> {B} transform of an instrument's frame.
- `io/`: the files: `parsing` (the checks and `InputError`), `json_files` (geometry,
  instrument, targets, transforms), `csv_files` (campaigns), `plans`, `writing` (atomic).
"""

from .io import InputError as InputError
from .io import load_geometry as load_geometry
from .io import load_measurements as load_measurements
from .io import save_geometry as save_geometry
from .io import save_measurements as save_measurements
from .measurement import NOISE_TYPES as NOISE_TYPES
from .measurement import DistanceMeasurements as DistanceMeasurements
from .measurement import DistanceSetup as DistanceSetup
from .measurement import Measurements as Measurements
from .measurement import PointMeasurements as PointMeasurements
from .measurement import SimulatedCampaign as SimulatedCampaign
from .simulation import ReachableDraws as ReachableDraws
from .simulation import add_pose_noise as add_pose_noise
from .simulation import sample_commands as sample_commands
from .simulation import sample_reachable as sample_reachable
from .simulation import simulate_free_poses as simulate_free_poses
from .simulation import simulate_measurements as simulate_measurements
