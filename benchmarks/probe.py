"""One entry point in this process, with JAX's compile events recorded (a child of
`python -m benchmarks --compile`; runs under any installed stewart_jax, the pinned
baseline's too, so it imports nothing from the benchmarks package).

    python probe.py RESULT.json cli ARG...      # stewart_jax.cli.main([ARG...])
    python probe.py RESULT.json python FILE.py  # a Python block (the README quick-start)

RESULT.json: wall seconds inside the process (import included), the summed durations of
tracing, lowering and backend compilation (`jax.monitoring`), and the number of programs
compiled and loaded from the persistent cache.
"""

import contextlib
import io
import json
import runpy
import sys
import time

START = time.perf_counter()

import jax  # noqa: E402
from jax import monitoring  # noqa: E402

EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "tracing_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lowering_s",
    "/jax/core/compile/backend_compile_duration": "backend_compile_s",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_retrieval_s",
}
totals = dict.fromkeys(EVENTS.values(), 0.0) | {"programs": 0, "cache_hits": 0}
compiled = {}  # program name -> backend compile seconds, summed over its compilations
traced = {}  # function name -> tracing seconds


def _duration(event, seconds, fun_name=None, **_):
    if event in EVENTS:
        totals[EVENTS[event]] += seconds
        if event == "/jax/core/compile/jaxpr_trace_duration":
            traced[fun_name] = traced.get(fun_name, 0.0) + seconds
        if event == "/jax/core/compile/backend_compile_duration":
            totals["programs"] += 1
            compiled[fun_name] = compiled.get(fun_name, 0.0) + seconds


def _event(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        totals["cache_hits"] += 1


monitoring.register_event_duration_secs_listener(_duration)
monitoring.register_event_listener(_event)


def main():
    result, kind, *rest = sys.argv[1:]
    jax.config.update("jax_enable_x64", True)
    with contextlib.redirect_stdout(io.StringIO()):
        if kind == "cli":
            from stewart_jax.cli import main as cli

            code = cli(rest)
            if code:
                raise SystemExit(f"exit {code}: {' '.join(rest)}")
        else:
            runpy.run_path(rest[0], run_name="__main__")
    totals["wall_s"] = time.perf_counter() - START
    try:  # memory mappings at the end (Linux): about a few per compiled kernel
        with open("/proc/self/maps") as f:
            totals["mappings"] = sum(1 for _ in f)
    except OSError:
        totals["mappings"] = None
    totals["compiled"] = dict(sorted(compiled.items(), key=lambda kv: -kv[1]))
    totals["traced"] = dict(sorted(traced.items(), key=lambda kv: -kv[1])[:10])
    with open(result, "w") as f:
        json.dump(totals, f)


if __name__ == "__main__":
    main()
