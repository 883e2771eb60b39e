"""`stewart-jax example`: the shipped example campaign, copied out."""

import importlib.resources

from ..campaign.io.writing import atomic_write_bytes
from .common import _output_dir

EXAMPLE_FILES = {
    "nominal.json": "the paper's nominal geometry (section 4.2)",
    "measurements.csv": "a fixed-leg campaign of a perturbed platform: 18 configurations a leg, "
    "Table II noise V",
    "holdout.csv": "40 free poses of the same platform, held back for verify",
    "truth.json": "the platform that was measured (simulated), to compare with",
}


def cmd_example(args) -> int:
    out = _output_dir(args.output_dir, list(EXAMPLE_FILES), [], args.overwrite)
    out.mkdir(exist_ok=True)
    source = importlib.resources.files("stewart_jax") / "data" / "example"
    for name in EXAMPLE_FILES:
        atomic_write_bytes(out / name, (source / name).read_bytes())
    width = max(map(len, EXAMPLE_FILES))
    for name, what in EXAMPLE_FILES.items():
        print(f"  {out / name!s:<{width + len(str(out)) + 1}}  {what}")
    print("next:\n"
          f"  stewart-jax calibrate --nominal {out}/nominal.json --measurements "
          f"{out}/measurements.csv --output {out}/calibrated.json\n"
          f"  stewart-jax verify --geometry {out}/calibrated.json --measurements "
          f"{out}/holdout.csv --nominal {out}/nominal.json")  # fmt: skip
    return 0
