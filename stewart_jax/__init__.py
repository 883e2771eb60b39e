"""stewart_jax: differentiable kinematic calibration of Stewart platforms in JAX.

Implements Zhuang & Roth (1993), "Method for Kinematic Calibration of Stewart Platforms",
J. Robotic Systems 10(3). Float64 throughout: importing the package enables `jax_enable_x64`.

Importing it before JAX's CPU backend starts also turns off XLA:CPU's concurrency-optimised
scheduler (`XLA_FLAGS`, unless the flag is already set): with it, vmapped batches of the
identification (calibrate_batch, 64 data sets and more) and of the design's robust slacks
stalled forever in jaxlib 0.10 (every thread idle, the result never ready). Not in a process
with several forced CPU devices (`--xla_force_host_platform_device_count=N`, N > 1): there
the other scheduler deadlocked a study's program running on two devices at once (its third
round never returned, every time), and XLA's default ran it.
"""

import os
import re

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
_XLA_FLAGS = os.environ.get("XLA_FLAGS", "")
_DEVICES = re.search(r"--xla_force_host_platform_device_count=(\d+)", _XLA_FLAGS)
if _FLAG not in _XLA_FLAGS and not (_DEVICES and int(_DEVICES.group(1)) > 1):
    os.environ["XLA_FLAGS"] = f"{_XLA_FLAGS} {_FLAG}=false".strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

__version__ = "0.2.1"

from .cache import use_compilation_cache  # noqa: E402
from .calibration import (  # noqa: E402
    Calibration,
    CalibrationBatch,
    calibrate,
    calibrate_batch,
    compare_models,
)  # noqa: E402
from .geometry import Geometry, perturb_geometry, table1_leg1, zhuang_roth_1993  # noqa: E402
from .identification import (  # noqa: E402
    LegDiagnostics,
    identification_jacobian,
    identify_legs,
    leg_cost,
    leg_residuals,
    pairwise_residuals,
)
from .io import (  # noqa: E402
    InputError,
    load_geometry,
    load_measurements,
    save_geometry,
    save_measurements,
)
from .joint import identify_joint, joint_residuals  # noqa: E402
from .kinematics import (  # noqa: E402
    ANY_MODE,
    ForwardKinematics,
    WorkingMode,
    compensate,
    forward_kinematics,
    implicit_forward_kinematics,
    inverse_kinematics,
)
from .lm import LMResult, levenberg_marquardt  # noqa: E402
from .measurement import (  # noqa: E402
    NOISE_TYPES,
    DistanceMeasurements,
    DistanceSetup,
    Measurements,
    PointMeasurements,
    ReachableDraws,
    SimulatedCampaign,
    add_pose_noise,
    sample_commands,
    sample_reachable,
    simulate_free_poses,
    simulate_measurements,
)
from .output_error import OutputErrorCalibration  # noqa: E402
from .planning import (  # noqa: E402
    DesignConstraints,
    DesignResult,
    Plan,
    design,
    random_plans,
)
from .reports import Report, report  # noqa: E402
from .uncertainty import observability, pose_error_rms, predicted_pose_error  # noqa: E402
from .verification import (  # noqa: E402
    PoseErrors,
    Verification,
    pose_errors,
    pose_errors_from,
    verify,
)

__all__ = [
    "ANY_MODE",
    "NOISE_TYPES",
    "Calibration",
    "CalibrationBatch",
    "DesignConstraints",
    "DesignResult",
    "DistanceMeasurements",
    "DistanceSetup",
    "ForwardKinematics",
    "Geometry",
    "InputError",
    "LMResult",
    "LegDiagnostics",
    "Measurements",
    "OutputErrorCalibration",
    "Plan",
    "PointMeasurements",
    "PoseErrors",
    "ReachableDraws",
    "Report",
    "SimulatedCampaign",
    "Verification",
    "WorkingMode",
    "add_pose_noise",
    "calibrate",
    "calibrate_batch",
    "use_compilation_cache",
    "compare_models",
    "compensate",
    "design",
    "forward_kinematics",
    "identification_jacobian",
    "identify_joint",
    "identify_legs",
    "implicit_forward_kinematics",
    "inverse_kinematics",
    "joint_residuals",
    "leg_cost",
    "leg_residuals",
    "levenberg_marquardt",
    "load_geometry",
    "load_measurements",
    "observability",
    "pairwise_residuals",
    "perturb_geometry",
    "pose_error_rms",
    "pose_errors",
    "pose_errors_from",
    "predicted_pose_error",
    "random_plans",
    "report",
    "sample_commands",
    "sample_reachable",
    "save_geometry",
    "save_measurements",
    "simulate_free_poses",
    "simulate_measurements",
    "table1_leg1",
    "verify",
    "zhuang_roth_1993",
]
