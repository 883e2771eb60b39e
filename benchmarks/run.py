"""Side-by-side benchmarks: stewart_jax against its baselines, measured in the same run.

    pip install -e ".[bench]"
    python -m benchmarks [--quick]
    python -m benchmarks --compile [--baseline PINNED/.venv/bin/python]   # compile profile
    python -m benchmarks --soak                                          # a long session
    python -m benchmarks --soak-designs [--baseline PINNED/.venv/bin/python]  # designs alone
    python -m benchmarks --launch-soak                                   # 50 2-process starts
    python -m benchmarks --stages                                        # the stage profile
    python -m benchmarks [--compile] --compare OLD.json                  # ratios to a run

Every row times a baseline and the project on the same data, reports the project's compile
time apart from its steady state (best of several runs, `block_until_ready`), and prints
the ratio. Python-loop baselines run on a subset and are scaled per solve. Writes
benchmarks/results.json and benchmarks/results.md.
"""

import argparse
import json
import time
from pathlib import Path

import stewart_jax as sj
from benchmarks.fresh import cold_start_row, fresh_process_rows, suite_row
from benchmarks.kernels import (
    batch_row,
    fk_rows,
    identification_rows,
    monte_carlo_row,
    public_api_rows,
    study_processes_row,
)
from benchmarks.timing import HERE, fmt, run_meta


def _target(r):
    """The issue-13 target of a row and whether it is met."""
    if "target_ratio" in r:
        ratio = min(t for t in r["baselines"].values()) / r["project_s"]
        return f"≥ {r['target_ratio']}x", ratio >= r["target_ratio"]
    if "target_per_s" in r:
        return f"≥ {r['target_per_s']:.0e}/s", r["project_per_s"] >= r["target_per_s"]
    if "target_s" in r:
        text, met = f"≤ {r['target_s']:g} s", r["project_s"] <= r["target_s"]
        if "target_no_cache_s" in r:
            off = r["baselines"]["same, compilation cache off"]
            text += f" (cache off ≤ {r['target_no_cache_s']:g} s)"
            met = met and off <= r["target_no_cache_s"]
        return text, met
    if "target_fk_per_s" in r:
        return f"≥ {r['target_fk_per_s']:.0e}/s", r["project_per_s"] >= r["target_fk_per_s"]
    if "target_baseline_ratio" in r:
        ratio = max(r["baselines"].values()) / r["project_s"]
        return f"≥ {r['target_baseline_ratio']}x", ratio >= r["target_baseline_ratio"]
    return "", None


def compare(new_path: Path, old_path: Path) -> str:
    """Each row of `new_path` next to the same row of `old_path` (an earlier run's JSON):
    the ratio of the project's times, new / old (below 1: faster)."""
    new, old = (json.loads(Path(p).read_text()) for p in (new_path, old_path))
    before = {r["row"]: r for r in old["rows"]}
    lines = [f"{new['meta'].get('commit', '?')} ({new['meta']['date']}) against "
             f"{old['meta'].get('commit', '?')} ({old['meta']['date']}): project time, new / old",
             "", "| row | new | old | new / old |", "|---|---|---|---|"]  # fmt: skip
    for r in new["rows"]:
        o = before.get(r["row"])
        if o is None:
            lines.append(f"| {r['row']} | {fmt(r['project_s'])} | — | — |")
        else:
            lines.append(f"| {r['row']} | {fmt(r['project_s'])} | {fmt(o['project_s'])} | "
                         f"{r['project_s'] / o['project_s']:.3g}x |")  # fmt: skip
    return "\n".join(lines) + "\n"


PINNED_DESIGNS = 60  # --soak-designs --baseline: the pinned commit's designs


def _pinned_label(python: str | None) -> str | None:
    """The commit an interpreter's stewart_jax was installed from (its source tree's HEAD)."""
    if python is None:
        return None
    import subprocess

    from benchmarks.compile import _tree_of

    try:
        tree = _tree_of(python)
        out = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, check=True)  # fmt: skip
        return out.stdout.strip()
    except (SystemExit, subprocess.CalledProcessError, OSError):
        return python


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--compile", action="store_true",
                        help="the compile profile of each entry point (benchmarks/compile.py) "
                        "and the ratio rows; writes compile_results.json and .md")
    parser.add_argument("--baseline", metavar="PYTHON",
                        help="with --compile: the interpreter of a venv with the pinned commit "
                        "installed; every row is measured under it too, in the same run")
    parser.add_argument("--only", nargs="+", metavar="NAME",
                        help="with --compile: only the entry points whose name contains NAME, "
                        "merged into the last profile's rows (no ratio rows)")
    parser.add_argument("--soak", action="store_true",
                        help="the long-session row (benchmarks/soak.py) under both XLA:CPU "
                        "scheduler settings; writes soak_results.json")
    parser.add_argument("--launch-soak", action="store_true",
                        help="start study --processes 2 50 times beside a one-process study "
                        "(benchmarks/launch.py); writes launch_results.json")
    parser.add_argument("--targets", action="store_true",
                        help="the hot-loop targets (benchmarks/targets.py), with --baseline "
                        "the pinned commit's figures from the same run")
    parser.add_argument("--stages", action="store_true",
                        help="the stage profile (benchmarks/stages.py): FK per solve, a Monte "
                        "Carlo trial's and a design step's stages; writes stage_results.json")
    parser.add_argument("--soak-designs", action="store_true",
                        help="the designs' long session alone (200 designs over configurations "
                        "7..48, both methods, two objectives); with --baseline, the pinned "
                        "commit's too; merged into soak_results.json")
    parser.add_argument("--budget", type=float, default=7200, metavar="SECONDS",
                        help="with --soak-designs: stop our designs after this long (sampled)")
    parser.add_argument("--ledger", action="store_true",
                        help="the compile ledger (benchmarks/ledger.py): every CLI verb's "
                        "programs, HLO sizes, tracing, compile and run seconds, with "
                        "--baseline the pinned commit's from the same run; writes "
                        "ledger_results.json and .md")
    parser.add_argument("--second-baseline", metavar="PYTHON",
                        help="with --ledger: a second pinned commit's interpreter, for the "
                        "import and calibrate verbs")
    parser.add_argument("--suite-ledger", metavar="DIR",
                        help="with --ledger: the suite's 20 slowest tests from a run of the "
                        "README's test command with STEWART_JAX_LEDGER=DIR")
    parser.add_argument("--compare", metavar="OLD.json",
                        help="print each row's ratio to an earlier run's JSON and exit")
    parser.add_argument("--suite", action="store_true",
                        help="also time the README's test command (minutes); with --compile, "
                        "only the suite rows (the full suite, the fast tier, and the pinned "
                        "commit's suite under --baseline), merged into compile_results")
    parser.add_argument("--only-study", action="store_true",
                        help="run only the study processes row and update the saved tables")
    args = parser.parse_args(argv)
    if args.compare:
        latest = "compile_results.json" if args.compile else "results.json"
        print(compare(HERE / latest, Path(args.compare)))
        return
    if args.ledger:
        from benchmarks import ledger

        path = HERE / "ledger_results.json"
        saved = json.loads(path.read_text()) if path.exists() else {"rows": [], "meta": {}}
        rows, meta = saved["rows"], saved["meta"]
        if not args.suite_ledger or args.only:
            new_rows = ledger.ledger_rows(args.baseline, args.only, args.second_baseline)
            names = {r["row"] for r in new_rows}
            rows = ([r for r in rows if r["row"] not in names] + new_rows if args.only
                    else new_rows)  # fmt: skip
            meta = meta | {"verbs": run_meta(args.quick) | {
                "baseline": args.baseline, "pinned_label": _pinned_label(args.baseline),
                "second_baseline": args.second_baseline,
                "second_label": _pinned_label(args.second_baseline)}}  # fmt: skip
        suite = saved.get("suite")
        if args.suite_ledger:
            suite = ledger.suite_ledger(Path(args.suite_ledger))
            meta = meta | {"suite": run_meta(args.quick)}
        path.write_text(json.dumps({"meta": meta, "rows": rows, "suite": suite}, indent=2)
                        + "\n")  # fmt: skip
        v = meta["verbs"]
        text = (f"Measured {v['date']} at {v['commit']} on {v['cores']} {v['machine']} cores, "
                f"jax {v['jax']}, caches off for the cold runs; the pinned commit "
                f"{v.get('pinned_label') or 'none'} in the same run, one verb after the other."
                + (f" The suite's tests: {meta['suite']['date']} at "
                   f"{meta['suite']['commit']}." if "suite" in meta else "") + "\n\n"
                + ledger.table(rows, suite, meta))  # fmt: skip
        (HERE / "ledger_results.md").write_text(text)
        print(text)
        return
    if args.compile:
        from benchmarks.compile import compile_rows, ratio_rows, suite_rows, table

        if args.suite:  # the suite rows alone, merged into the last profile's results
            saved = json.loads((HERE / "compile_results.json").read_text())
            rows = [r for r in saved["rows"]
                    if not r["row"].startswith(("README test", "fast tier"))]
            rows += suite_rows(args.baseline)
            meta = saved["meta"] | {"suite": run_meta(args.quick) | {"baseline": args.baseline}}
        elif args.only:  # these entry points again, merged into the last profile's rows
            saved = json.loads((HERE / "compile_results.json").read_text())
            new = compile_rows(args.baseline, args.only)
            names = {r["row"] for r in new}
            rows = [r for r in saved["rows"] if r["row"] not in names] + new
            meta = saved["meta"] | {"only": run_meta(args.quick) | {
                "baseline": args.baseline, "entry_points": sorted(names)}}  # fmt: skip
        else:
            rows = compile_rows(args.baseline, args.only)
            rows += ratio_rows(args.baseline)
            meta = run_meta(args.quick) | {"baseline": args.baseline}
        (HERE / "compile_results.json").write_text(
            json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
        suite, only = meta.get("suite"), meta.get("only")
        text = (f"Measured {meta['date']} at {meta['commit']} on {meta['cores']} "
                f"{meta['machine']} cores, jax {meta['jax']}; the pinned commit in the same "
                "run" + (f" (the test-suite rows {suite['date']} at {suite['commit']}, the "
                         "pinned suite in their run)" if suite else "")
                + (f" (the entry points {', '.join(only['entry_points'])} again "
                   f"{only['date']} at {only['commit']}, the pinned commit in their run)"
                   if only else "") + ".\n\n"
                + table(rows))  # fmt: skip
        (HERE / "compile_results.md").write_text(text)
        print(text)
        return
    if args.launch_soak:
        from benchmarks.launch import launch_soak

        row = launch_soak(5 if args.quick else 50)
        (HERE / "launch_results.json").write_text(
            json.dumps({"meta": run_meta(args.quick), "rows": [row]}, indent=2) + "\n")
        print(json.dumps({k: v for k, v in row.items() if k != "runs"}, indent=2))
        return
    if args.targets:
        from benchmarks.targets import table as targets_table
        from benchmarks.targets import target_rows

        rows = target_rows(args.baseline, args.quick)
        meta = run_meta(args.quick) | {"baseline": args.baseline}
        (HERE / "targets_results.json").write_text(
            json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
        text = (f"Measured {meta['date']} on {meta['cores']} {meta['machine']} cores"
                f"{' (--quick)' if args.quick else ''}: this commit and the pinned one "
                "in the same run, one after the other, fresh processes, cache off.\n\n"
                + targets_table(rows))  # fmt: skip
        (HERE / "targets_results.md").write_text(text)
        print(text)
        return
    if args.stages:
        from benchmarks.stages import stage_rows

        rows = stage_rows(args.quick)
        (HERE / "stage_results.json").write_text(
            json.dumps({"meta": run_meta(args.quick), "rows": rows}, indent=2) + "\n")
        print(json.dumps(rows, indent=2))
        return
    if args.soak_designs:
        from benchmarks.compile import soak_rows

        # designs alone, under the package's scheduler setting; the pinned commit's first
        # PINNED_DESIGNS too: its designs compile one by one, its growth is linear, and 200
        # would pass vm.max_map_count (65530) there
        designs = 200 if not args.quick else 12
        rows = soak_rows(0, 1, designs, settings=("false",), timeout_s=int(args.budget) + 600,
                         budget_s=args.budget)  # fmt: skip
        if args.baseline:
            rows += soak_rows(0, 1, min(designs, PINNED_DESIGNS), settings=("false",),
                              python=args.baseline, label=" (pinned commit)", timeout_s=7200)
        saved = json.loads((HERE / "soak_results.json").read_text())
        keep = [r for r in saved["rows"] if not r["row"].startswith("soak") or
                not r["row"].split(": ")[1].startswith("0 calibrations")]  # fmt: skip
        (HERE / "soak_results.json").write_text(json.dumps(
            {"meta": saved["meta"] | {"designs": run_meta(args.quick)}, "rows": keep + rows},
            indent=2) + "\n")  # fmt: skip
        print(json.dumps(rows, indent=2))
        return
    if args.soak:
        from benchmarks.compile import soak_rows

        rows = soak_rows(2000 if not args.quick else 200, 40 if not args.quick else 8,
                         200 if not args.quick else 12)  # fmt: skip
        (HERE / "soak_results.json").write_text(
            json.dumps({"meta": run_meta(args.quick), "rows": rows}, indent=2) + "\n")
        print(json.dumps(rows, indent=2))
        return
    g = sj.zhuang_roth_1993()
    q = args.quick
    if args.only_study:  # one row, merged into the last full run's results
        saved = json.loads((HERE / "results.json").read_text())
        row = study_processes_row(512 if q else 2048, 64)
        rows = [r for r in saved["rows"] if not r["row"].startswith("stewart-jax study")]
        meta = saved["meta"] | {"study_row_date": time.strftime("%Y-%m-%d")}
        _write(meta, rows + [row], meta.get("quick", False))
        return
    rows = public_api_rows(g, repeats=5 if q else 20)
    rows.append(batch_row(g, 200 if q else 1000, scipy_sets=4 if q else 10))
    rows.append(cold_start_row())
    rows += fresh_process_rows(q)
    rows += fk_rows(g, [1000, 10000, 100000] if q else [1000, 10000, 100000, 1000000],
                    subset=100 if q else 300)  # fmt: skip
    rows += identification_rows(g, [1000] if q else [1000, 10000], scipy_sets=5 if q else 20)
    rows.append(monte_carlo_row(g, 64 if q else 250, 1 if q else 2))
    rows.append(study_processes_row(512 if q else 2048, 64))
    if args.suite:
        rows.append(suite_row())
    _write(run_meta(q), rows, q)


def _write(meta, rows, q):
    for r in rows:
        if "efficiency" in r:  # a measurement, not a target
            r["target_met"] = None
            continue
        r["target"], r["target_met"] = _target(r)
    (HERE / "results.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    study = f" (the study row {meta['study_row_date']})" if "study_row_date" in meta else ""
    lines = [
        f"Measured {meta['date']}{study} on {meta['cores']} {meta['machine']} cores "
        f"({meta['device']}), jax {meta['jax']}{' (--quick)' if q else ''}. Times are the best "
        "of the repeats (their range in brackets); every baseline ran in the same run on the "
        "same machine.",
        "",
        "| benchmark | stewart_jax | per second | compile | baseline | baseline time | ratio "
        "| target | met |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        spread = r.get("spread_s")
        ours = fmt(r["project_s"]) + (
            f" [{fmt(spread[0])}-{fmt(spread[1])}]" if spread and len(spread) > 1
            and spread[1] > spread[0] else "")  # fmt: skip
        if "kernel_s" in r:
            ours += f"; kernel {fmt(r['kernel_s'])}"
        met = {True: "yes", False: "no", None: ""}[r["target_met"]]
        items = list(r["baselines"].items()) or [("—", None)]
        for i, (name, t) in enumerate(items):
            head = (f"| {r['row']} | {ours} | {r['project_per_s']:.3g} | {r['compile_s']:.2g} s"
                    if i == 0 else "| | | |")  # fmt: skip
            tail = f"| {r['target']} | {met} |" if i == 0 else "| | |"
            if t is None:
                lines.append(f"{head} | — | — | — {tail}")
            else:
                lines.append(f"{head} | {name} | {fmt(t)} | {t / r['project_s']:.3g}x {tail}")
    text = "\n".join(lines) + "\n"
    (HERE / "results.md").write_text(text)
    print(text)
