"""`stewart-jax design`: a measurement plan (`planning.design`) written as a plan CSV."""

import math

import jax

from ..campaign.io.json_files import load_geometry
from ..campaign.io.parsing import InputError
from ..campaign.io.plans import save_plan
from ..model.geometry import zhuang_roth_1993
from ..planning.constraints import DesignConstraints
from ..planning.optimiser import design
from .common import _output_file


def cmd_design(args) -> int:
    inputs = [args.nominal] if args.nominal else []
    out = _output_file(args.output, inputs, args.overwrite)
    nominal = load_geometry(args.nominal) if args.nominal else zhuang_roth_1993()
    for name in ("restarts", "steps"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name}: must be at least 1, got {getattr(args, name)}")
    try:
        constraints = DesignConstraints(
            stroke=tuple(args.stroke),
            joint_angle_rad=math.radians(args.joint_angle),
            max_tilt_rad=math.radians(args.max_tilt),
            max_fk_condition=args.max_condition,
            robust_m=args.margin,
        )
        result = design(
            jax.random.PRNGKey(args.seed), nominal, args.configurations, method=args.method,
            objective=args.objective, constraints=constraints, restarts=args.restarts,
            steps=args.steps, progress=True,
        )  # fmt: skip
    except ValueError as e:
        raise InputError(str(e)) from None
    save_plan(result.plan.fixed_leg, result.plan.commands, out)
    v, v0 = result.values, result.start_values
    print(
        f"designed {len(result.plan.fixed_leg)} configurations ({args.method}, objective "
        f"{args.objective}): {v0[args.objective]:.4g} at the random start -> "
        f"{v[args.objective]:.4g}; predicted RMS parameter error {v0['a-opt']:.3g} -> "
        f"{v['a-opt']:.3g} m, RMS position error {v0['pose']:.3g} -> {v['pose']:.3g} m "
        "(Table II noise V)"
    )
    back = int(result.reverted[result.restart])
    if back:  # moves the nominal allowed that a robust platform's FK refused
        unit = "groups" if args.method == "per-leg" else "rows"
        print(f"{back} {unit} of the kept restart went back to an earlier checked plan "
              "(a robust platform's FK refused their moves)")  # fmt: skip
    print(f"wrote {out}")
    return 0
