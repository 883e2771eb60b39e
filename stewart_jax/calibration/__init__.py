"""Calibration (problem 3) and its checks: above `campaign`.

- `per_leg`: the paper's per-leg identification (eqs. 7-13).
- `joint`: the joint method (every row constrains every leg; the reading scale).
- `lift`: closed-form starts that need no nominal.
- `outliers`: robust scale and suspect rows.
- `uncertainty`: covariance, observability and the predicted pose error.
- `kernel`: every start's solves vmapped, the best per leg; counts and undetermined
  parameters.
- `results`: `Calibration`, `CalibrationBatch`.
- `cross_validation`: held-out leg residuals (`folds`).
- `front`: `calibrate`, the one entry point of every method.
- `batch`: `calibrate_batch`.
- `comparison`: `compare_models`.
- `output_error/`: the output-error method through the FK: `model` (predictions and the
  solve), `gauge` (what the data cannot determine), `front` (`calibrate_output_error`,
  `predict`).
- `verification`: pose errors of a calibration on held-back measurements (`verify`).
- `consistency`: the error expected on held-back rows from the instrument's noise and the
  predicted machine error, and whether the measured one is consistent with it.
"""

from .batch import calibrate_batch as calibrate_batch
from .comparison import compare_models as compare_models
from .front import calibrate as calibrate
from .joint import identify_joint as identify_joint
from .joint import joint_residuals as joint_residuals
from .output_error import OutputErrorCalibration as OutputErrorCalibration
from .per_leg import LegDiagnostics as LegDiagnostics
from .per_leg import identification_jacobian as identification_jacobian
from .per_leg import identify_legs as identify_legs
from .per_leg import leg_cost as leg_cost
from .per_leg import leg_residuals as leg_residuals
from .per_leg import pairwise_residuals as pairwise_residuals
from .results import Calibration as Calibration
from .results import CalibrationBatch as CalibrationBatch
from .uncertainty import observability as observability
from .uncertainty import pose_error_rms as pose_error_rms
from .uncertainty import predicted_pose_error as predicted_pose_error
from .verification import PoseErrors as PoseErrors
from .verification import Verification as Verification
from .verification import pose_errors as pose_errors
from .verification import pose_errors_from as pose_errors_from
from .verification import verify as verify
