"""Design of the measurement configurations (`stewart-jax design`): above `calibration`.

- `constraints`: stroke, joint cones, tilt and FK solvability with margins; feasibility.
- `objectives`: plans, the noise model, information and the objectives.
- `sampling`: random feasible plans (the baseline, and the optimiser's restarts).
- `optimiser`: `design` (optax Adam over vmapped restarts, each chunk of steps checked exactly).
- `monte_carlo`: a designed plan against random ones, by simulated calibration.
"""

from .constraints import DesignConstraints as DesignConstraints
from .monte_carlo import compare_with_random as compare_with_random
from .objectives import Plan as Plan
from .objectives import bucket_configurations as bucket_configurations
from .objectives import objective_values as objective_values
from .objectives import padded_layout as padded_layout
from .optimiser import DesignResult as DesignResult
from .optimiser import design as design
from .sampling import random_plans as random_plans
