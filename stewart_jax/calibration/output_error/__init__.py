"""The output-error method: measured minus predicted through the differentiable forward
kinematics (target points, full poses, distances).

- `model`: the prediction, the residuals, their Jacobian and the gauge-projected solve.
- `gauge`: the gauge directions and the undetermined combinations.
- `front`: `calibrate_output_error`, `OutputErrorCalibration` and `predict`.
"""

from .front import OutputErrorCalibration as OutputErrorCalibration
from .front import calibrate_output_error as calibrate_output_error
from .front import predict as predict
