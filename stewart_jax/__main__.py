"""`python -m stewart_jax`: the `stewart-jax` command line."""

from .cli.parser import main

raise SystemExit(main())
