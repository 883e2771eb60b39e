"""`python -m stewart_jax`: the `stewart-jax` command line."""

from .cli.parser import run

run()
