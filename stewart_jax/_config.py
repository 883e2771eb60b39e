"""The process settings every stewart_jax import makes first: float64 throughout
(`jax_enable_x64`) and, before JAX's CPU backend starts, the XLA:CPU scheduler flag.

Importing it before JAX's CPU backend starts also turns off XLA:CPU's concurrency-optimised
scheduler (`XLA_FLAGS`, unless the flag is already set): with it, vmapped batches of the
identification (calibrate_batch, 64 data sets and more) and of the design's robust slacks
stalled forever in jaxlib 0.10 (every thread idle, the result never ready). Not in a process
with several forced CPU devices (`--xla_force_host_platform_device_count=N`, N > 1): there
the other scheduler deadlocked a study's program running on two devices at once (its third
round never returned, every time), and XLA's default ran it.
"""

import os
import re

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
_XLA_FLAGS = os.environ.get("XLA_FLAGS", "")
_DEVICES = re.search(r"--xla_force_host_platform_device_count=(\d+)", _XLA_FLAGS)
if _FLAG not in _XLA_FLAGS and not (_DEVICES and int(_DEVICES.group(1)) > 1):
    os.environ["XLA_FLAGS"] = f"{_XLA_FLAGS} {_FLAG}=false".strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
