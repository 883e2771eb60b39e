"""What `import stewart_jax` costs, by module, and which ml_dtypes it runs with (issue 55,
item 4: a warm run's first part).

    python benchmarks/import_profile.py [--repeats 3]

Fresh processes, best of `--repeats`: `import ml_dtypes` alone (after numpy), `import jax`,
`import stewart_jax`, and the slowest modules of one `-X importtime` run. The versions are
this environment's; run it in a venv with another ml_dtypes to compare (the numbers in
`import_profile.md` are two such venvs, measured in one run).
"""

import argparse
import json
import subprocess
import sys

CHILD = """
import time, json
t0 = time.perf_counter(); import numpy; t1 = time.perf_counter()
import ml_dtypes; t2 = time.perf_counter()
import jax; t3 = time.perf_counter()
import stewart_jax; t4 = time.perf_counter()
print(json.dumps({"numpy": t1 - t0, "ml_dtypes": t2 - t1, "jax": t3 - t2,
                  "stewart_jax": t4 - t3, "total": t4 - t0,
                  "ml_dtypes_version": ml_dtypes.__version__, "jax_version": jax.__version__}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    runs = [json.loads(subprocess.run([sys.executable, "-c", CHILD], capture_output=True,
                                      text=True, check=True).stdout)
            for _ in range(args.repeats)]  # fmt: skip
    best = {k: min(r[k] for r in runs) for k in runs[0] if not k.endswith("version")}
    print(json.dumps(best | {k: runs[0][k] for k in runs[0] if k.endswith("version")}))
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", "import stewart_jax"],
                         capture_output=True, text=True, check=True).stderr  # fmt: skip
    rows = []
    for line in out.splitlines()[1:]:  # "import time: self [us] | cumulative | name"
        own, _, name = line.removeprefix("import time:").split("|")
        rows.append((int(own), name.strip()))
    for own, name in sorted(rows, reverse=True)[:8]:
        print(f"{own / 1e6:8.3f} s  {name}")


if __name__ == "__main__":
    main()
