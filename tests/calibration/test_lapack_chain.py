"""The calibration kernel's LAPACK calls form one chain (docs/decisions.md, the
`ParallelBatchMap` stall): XLA:CPU runs independent thunks on every thread of its pool, and
two batched LAPACK calls that run side by side can each wait for parts queued behind the
other. So in every compiled form of the batched kernel, each LAPACK call must depend on
the one before it."""

import functools
import itertools
import re
import sys

import jax
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.calibration.batch import _fit_batch
from stewart_jax.calibration.kernel import _kernel_inputs
from stewart_jax.model.geometry import joint_parameters


def lapack_calls_side_by_side(hlo: str):
    """`(calls, pairs)`: the LAPACK custom calls of the entry computation of an optimised
    HLO module, and the pairs of them of which neither depends on the other."""
    entry = hlo[hlo.index("\nENTRY"):]
    entry = entry[: entry.index("\n}")]
    operands, calls = {}, []
    for line in entry.splitlines()[1:]:
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (.*)", line)
        if m:
            name, rhs = m.groups()
            operands[name] = set(re.findall(r"%([\w.\-]+)", rhs))
            target = re.search(r'custom_call_target="(\w*lapack\w*)"', rhs)
            if target:
                calls.append((name, target.group(1)))
    for name in operands:
        operands[name] &= operands.keys()  # instructions, not called computations
    ancestors = {}

    def up(name):
        if name not in ancestors:
            ancestors[name] = set().union(*({o} | up(o) for o in operands[name]))
        return ancestors[name]

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 20 * len(operands)))
    try:
        pairs = [(a, b) for a, b in itertools.combinations(calls, 2)
                 if a[0] not in up(b[0]) and b[0] not in up(a[0])]  # fmt: skip
    finally:
        sys.setrecursionlimit(limit)
    return calls, pairs


def test_the_checker_finds_two_independent_svds():
    def two(a, b):
        return jax.numpy.linalg.svd(a)[1], jax.numpy.linalg.svd(b)[1]

    x = np.ones((4, 5, 3))
    calls, pairs = lapack_calls_side_by_side(jax.jit(two).lower(x, x).compile().as_text())
    assert len(calls) == 2 and len(pairs) == 1


@pytest.mark.parametrize("method, nominal, lifts, count", [
    ("joint", True, (True, True), 5),  # per-leg lift, its SVD; joint lift, QR, SVD
    ("joint", True, (False, False), 3),  # calibrate_batch's first call: no lift
    ("joint", False, (True, True), 5),
    ("per-leg", True, (True, False), 4),  # lift, QR, SVD, the covariance's pseudo-inverse
])  # fmt: skip
def test_every_lapack_call_of_the_batched_kernel_waits_for_the_one_before(method, nominal,
                                                                          lifts, count):
    g = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(1), g, 0.03, 0.01)
    sets = [sj.simulate_measurements(jax.random.PRNGKey(s), truth, configurations=9,
                                     noise="V").measurements for s in (2, 3)]  # fmt: skip
    batch = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *sets)
    groups, rows, _ = _kernel_inputs(batch, np.ones(batch.fixed_leg.shape, bool))
    x = np.asarray(joint_parameters(g)) if nominal else None
    lowered = _fit_batch.lower(x, groups, rows, None, None, method=method, leg_scale=False,
                               loss="linear", max_iterations=100, per_leg=True,
                               lifts=lifts)  # fmt: skip
    calls, pairs = lapack_calls_side_by_side(lowered.compile().as_text())
    assert len(calls) == count, calls
    assert pairs == []


@pytest.mark.slow
def test_the_platform_study_chains_the_fits_of_its_stage_groups():
    """Points of different stages (m = 10: no per-leg lift; m = 18: both lifts) are fitted
    by two kernels in one program, the second after the first."""
    from stewart_jax.studies import platform_trials as ps
    from stewart_jax.studies.paper_trials import StudyPoint

    study = ps.CalibrationStudy()
    points = (StudyPoint.of(10, "V"), StudyPoint.of(18, "V"))
    groups = ps._point_groups(study, points, None)
    assert len(groups) == 2
    fn = jax.jit(functools.partial(ps._calibration_trials, study=study, groups=groups))
    keys = ps.trial_keys(jax.random.PRNGKey(0), 0, 2)
    noises = np.array([pt.noise for pt in points], np.float64)
    lowered = fn.lower(keys, sj.zhuang_roth_1993(), np.zeros((1, 6)), np.array([10, 18]),
                       noises)  # fmt: skip
    calls, pairs = lapack_calls_side_by_side(lowered.compile().as_text())
    assert len(calls) >= 7, calls
    assert pairs == []
