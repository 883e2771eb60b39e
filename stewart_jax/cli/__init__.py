"""The `stewart-jax` command line, the top layer: it only wires.

- `parser`: the argparse parser, `main` and the console script's `run`; it imports the
  verbs.
- one module a verb: `simulate`, `calibrate` (with `output_error`), `verify`, `design`,
  `study`, `reproduce`, `example`; no verb imports another.
- `common`: what the verbs share (outputs, reports, reading a campaign and its frame).
"""

from .parser import build_parser as build_parser
from .parser import main as main
from .parser import run as run
