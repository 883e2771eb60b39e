"""The platform model (eqs. 1-2) and its kinematics: above `numerics`.

- `geometry`: the joint centres, leg offsets and reading scales; the paper's platform.
- `rotations`: SO(3) helpers.
- `kinematics`: inverse kinematics, forward kinematics (problem 1, Newton), the implicit FK
  for gradients, and accuracy compensation (problems 2 and 4).
- `compensation`: the leg commands for desired poses on a machine, checked (`leg_commands`),
  and the poses to command a controller that keeps its own model (`corrected_poses`).
"""

from .compensation import CorrectedPoses as CorrectedPoses
from .compensation import LegCommands as LegCommands
from .compensation import corrected_poses as corrected_poses
from .compensation import leg_commands as leg_commands
from .geometry import Geometry as Geometry
from .geometry import perturb_geometry as perturb_geometry
from .geometry import table1_leg1 as table1_leg1
from .geometry import zhuang_roth_1993 as zhuang_roth_1993
from .implicit import implicit_forward_kinematics as implicit_forward_kinematics
from .kinematics import ANY_MODE as ANY_MODE
from .kinematics import ForwardKinematics as ForwardKinematics
from .kinematics import WorkingMode as WorkingMode
from .kinematics import compensate as compensate
from .kinematics import forward_kinematics as forward_kinematics
from .kinematics import inverse_kinematics as inverse_kinematics
