"""Issue 56's rate rows, each against the pinned 223c64c in the same run: Monte Carlo
trials per second, the sampler's share of a trial, proposals per kept draw, and
`calibrate_batch` per second.

    python benchmarks/study_rate.py --baseline PYTHON [--before PYTHON --before-name NAME]
                                    [--rounds 3] [--fk-reproduce]

Each round runs one fresh process per tree, the trees taking turns, the compilation cache
off; a row's number is the best over the rounds of each process's best of 3 calls after
the compiling one. In a process:

- **trials/s**: `run_trials` on a batch of 64 trials (m = 18, noise V, capacity 36, 30
  verification poses: the study's defaults), given the same 64 true platforms in every
  tree (`perturb_geometry` by the study's half-widths);
- **the sampler**: the trial's sampler program (`_sample_trials`: the campaign items of
  every (trial, leg) and a verification item per trial, one sampler call, and the unit
  noise draws) on the same keys and platforms; a tree whose trial is one program
  (223c64c) has `_sample` jitted on its own at the default options, as its trial program
  is compiled. Its time over the trial's is the sampler's share;
- **draws per kept draw**: the sampler's `drawn` over its `found`, for the campaign items
  and for the verification items (from 0.12.10 `drawn` is the draws up to an item's last
  kept one; before, the draws its rounds handed out);
- **calibrate_batch/s**: `batch_rate.py`'s probe (joint, m = 18, a batch of 200);
- with `--fk-reproduce`, issue 56's other speed lines: FK of 1e5 reachable poses and of
  1e5 random leg sets from home (`targets.py`'s probes, solves/s), and the full
  `stewart-jax reproduce`, cold (wall time).

The trees' kept draws and trial results are compared: equal draws, and how far the
trials' position errors are apart. Writes `study_rate_results.{json,md}` beside this file.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
from benchmarks.batch_rate import PROBE as BATCH_PROBE  # noqa: E402
from benchmarks.targets import _FK, _FK_REACHABLE  # noqa: E402

PROBE = textwrap.dedent("""
    import json, sys, time
    import jax, jax.numpy as jnp, numpy as np
    import stewart_jax as sj
    from stewart_jax.studies.paper_trials import StudyPoint, StudySettings, _sample, run_trials

    def best(f, *a):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(*a))
        first = time.perf_counter() - t0
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*a))
            times.append(time.perf_counter() - t0)
        return out, first, min(times)

    g = sj.zhuang_roth_1993()
    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    settings = StudySettings(capacity=36)
    points = [StudyPoint.of(18, "V")]
    truths = jax.jit(jax.vmap(lambda k: sj.perturb_geometry(
        jax.random.fold_in(k, 7), g, settings.perturbation_m,
        settings.offset_perturbation_m)))(keys)

    try:  # the trial's own sampler program (its compile options), where it has one
        from stewart_jax.studies.paper_trials import _sample_trials

        def sample(keys, truths):
            return _sample_trials(keys, truths, settings)[1:]
        own = True
    except ImportError:  # one trial program (223c64c): the sampler at its default options
        @jax.jit
        def sample(keys, truths):
            split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
            return _sample(split[:, 0], split[:, 2], truths, settings)
        own = False

    (draws, ver), sample_first, sample_s = best(sample, keys, truths)
    trials, trial_first, trial_s = best(
        lambda k, t: run_trials(k, g, points, settings=settings, truths=t), keys, truths)
    np.savez(sys.argv[1], commands=np.asarray(draws.commands),
             verify=np.asarray(ver.commands),
             position=np.asarray(trials.pos_err_mean_m),
             valid=np.asarray(trials.valid))
    print(json.dumps({
        "version": sj.__version__, "own_sampler_program": own,
        "trials_per_s": 64 / trial_s, "trial_s": trial_s,
        "trial_first_s": trial_first, "sampler_s": sample_s, "sampler_first_s": sample_first,
        "campaign_drawn": int(np.sum(draws.drawn)), "campaign_found": int(np.sum(draws.found)),
        "verify_drawn": int(np.sum(ver.drawn)), "verify_found": int(np.sum(ver.found)),
    }))
""")


def _env(path, cold=True):
    """A child's environment: the package's own XLA flags, the compilation cache off when
    `cold`, `path` (this tree) imported first."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "XLA_FLAGS")}
    if cold:
        env["STEWART_JAX_NO_CACHE"] = "1"
    if path:  # this tree; the others import their own install (or their wrapper's path)
        env["PYTHONPATH"] = path
    return env


def _run(python, path, script, *args, cold=True):
    """`python -c script *args` in a fresh process (`_env`): the JSON of its last line."""
    out = subprocess.run([python, "-c", script, *args], capture_output=True, text=True,
                         cwd=tempfile.gettempdir(), env=_env(path, cold))  # fmt: skip
    if out.returncode:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def _reproduce(python, path, scratch):
    """The full `stewart-jax reproduce`, cold (cache off), wall seconds."""
    out = scratch / "reproduce"
    t0 = time.perf_counter()
    subprocess.run([python, "-m", "stewart_jax", "reproduce", "--output-dir", str(out)],
                   env=_env(path), check=True, capture_output=True, cwd=scratch)  # fmt: skip
    wall = time.perf_counter() - t0
    shutil.rmtree(out)
    return wall


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="python of the pinned 223c64c")
    parser.add_argument("--baseline-name", default="223c64c")
    parser.add_argument("--before", help="python of the commit before (optional)")
    parser.add_argument("--before-name", default="before")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--fk-reproduce", action="store_true",
                        help="also FK's two rows and the full reproduce, cold")
    args = parser.parse_args()
    trees = {"this tree": (sys.executable, str(HERE.parent))}
    if args.before:
        trees[args.before_name] = (args.before, None)
    trees[args.baseline_name] = (args.baseline, None)
    runs = {name: [] for name in trees}
    scratch = Path(tempfile.mkdtemp())
    for r in range(args.rounds):
        for name, (python, path) in trees.items():
            saved = scratch / f"{len(runs[name])}-{name.replace(' ', '_')}.npz"
            res = _run(python, path, PROBE, str(saved))
            batch = _run(python, path, BATCH_PROBE, "200")
            res["calibrations_per_s"] = 200 / batch["best_s"]
            res["saved"] = str(saved)
            if args.fk_reproduce:
                for key, script in (("fk_reachable_per_s", _FK_REACHABLE),
                                    ("fk_random_per_s", _FK)):
                    res[key] = _run(python, path, script, str(saved) + key, "100000")["per_s"]
                res["reproduce_s"] = _reproduce(python, path, scratch)
            runs[name].append(res)
            print(f"round {r + 1} {name}: {res['trials_per_s']:.1f} trials/s, sampler "
                  f"{res['sampler_s'] * 1e3:.0f} ms of {res['trial_s'] * 1e3:.0f} ms, "
                  f"{res['calibrations_per_s']:.0f} calibrations/s", flush=True)
    extra = ("fk_reachable_per_s", "fk_random_per_s") if args.fk_reproduce else ()
    best = {name: {
        "trials_per_s": max(x["trials_per_s"] for x in rs),
        "trial_s": min(x["trial_s"] for x in rs),
        "sampler_s": min(x["sampler_s"] for x in rs),
        "calibrations_per_s": max(x["calibrations_per_s"] for x in rs),
        "campaign_proposals_per_kept": rs[0]["campaign_drawn"] / rs[0]["campaign_found"],
        "verify_proposals_per_kept": rs[0]["verify_drawn"] / rs[0]["verify_found"],
        **{k: max(x[k] for x in rs) for k in extra},
        **({"reproduce_s": min(x["reproduce_s"] for x in rs)} if args.fk_reproduce else {}),
    } for name, rs in runs.items()}  # fmt: skip
    for b in best.values():
        b["sampler_share"] = b["sampler_s"] / b["trial_s"]
    spread = {name: {k: max(x[k] for x in rs) / min(x[k] for x in rs)
                     for k in ("trial_s", "sampler_s", "calibrations_per_s", *extra,
                               *(("reproduce_s",) if args.fk_reproduce else ()))}
              for name, rs in runs.items()}  # fmt: skip
    ours = np.load(runs["this tree"][0]["saved"])
    base = np.load(runs[args.baseline_name][0]["saved"])
    same_draws = bool(np.array_equal(ours["commands"], base["commands"], equal_nan=True)
                      and np.array_equal(ours["verify"], base["verify"], equal_nan=True))
    ok = ours["valid"] & base["valid"]
    apart = float(np.max(np.abs(ours["position"][ok] - base["position"][ok]), initial=0.0))
    summary = {"best": best, "spread": spread, "same_draws": same_draws,
               "position_error_apart_m": apart,
               "valid_equal": bool(np.array_equal(ours["valid"], base["valid"])),
               "runs": runs}  # fmt: skip
    (HERE / "study_rate_results.json").write_text(json.dumps(summary, indent=2) + "\n")
    names = list(trees)
    b0, bb = best["this tree"], best[args.baseline_name]

    def row(label, key, fmt, target=""):
        cells = " | ".join(format(best[n][key], fmt) for n in names)
        ratio = b0[key] / bb[key]
        return f"| {label} | {cells} | {ratio:.2f}x | {target} |"

    md = [
        "# Issue 56's rate rows (`benchmarks/study_rate.py`)", "",
        f"{args.rounds} rounds, a fresh process per tree and row, trees taking turns, the "
        "compilation cache off; the best over the rounds of each process's best of 3.", "",
        f"| row | {' | '.join(names)} | this tree / {args.baseline_name} | target |",
        "|---|" + "---|" * (len(names) + 2),
        row("Monte Carlo trials/s (64, m = 18, V, capacity 36)", "trials_per_s", ".1f",
            ">= 5x"),
        row("the sampler alone, s a batch", "sampler_s", ".3f"),
        row("the sampler's share of a trial", "sampler_share", ".2f"),
        row("draws counted per kept campaign draw", "campaign_proposals_per_kept", ".2f"),
        row("draws counted per kept verification draw", "verify_proposals_per_kept", ".2f"),
        row("calibrate_batch/s (joint, m = 18, 200)", "calibrations_per_s", ".0f", ">= 1.3x"),
        *([row("FK solves/s, 1e5 reachable poses", "fk_reachable_per_s", ".3g", ">= 1.1x"),
           row("FK solves/s, 1e5 random leg sets from home", "fk_random_per_s", ".3g",
               ">= 1.25x"),
           row("full `reproduce`, cold, s", "reproduce_s", ".1f", "<= 0.5x")]
          if args.fk_reproduce else []),
        "",
        f"Kept draws equal to {args.baseline_name}'s: {'yes' if same_draws else 'no'}; "
        f"valid flags equal: {'yes' if summary['valid_equal'] else 'no'}; the trials' "
        f"mean position errors apart by at most {apart:.1e} m.",
        "The draws counted are each sampler's `drawn` over its `found`: before 0.12.10 the "
        "draws a round handed out (past an item's last kept one too), from 0.12.10 the "
        "draws up to each item's last kept one (`benchmarks/sampler_rounds.py` counts the "
        "rounds). A tree whose trial is one program (223c64c) has its sampler timed as a "
        "program of its own, which may run slower than inside the trial (a share above 1).",
        "Spread of the rounds (largest over smallest): " + "; ".join(
            f"{n}: " + ", ".join(f"{k} {v:.2f}" for k, v in s.items())
            for n, s in spread.items()) + ".", "",
    ]  # fmt: skip
    (HERE / "study_rate_results.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
