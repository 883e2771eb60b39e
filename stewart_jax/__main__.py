"""`python -m stewart_jax`: the `stewart-jax` command line."""

from .cli import main

raise SystemExit(main())
