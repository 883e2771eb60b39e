"""JAX's persistent compilation cache for the package's users: the second run of a script or
command loads its compiled computations from disk instead of compiling them again."""

import dataclasses
import functools
import hashlib
import os
import platform
import re
import time
from pathlib import Path

import jax
import jaxlib

from . import store

# The cache's bound on disk. Setting a bound also makes JAX lock the directory (a file lock,
# `filelock`) around every read and write: without it an entry is written in place, and a
# second process (a study's workers, the test suite's) can read an executable half
# written. The least recently used entries go first when the bound is reached.
CACHE_MAX_BYTES = 2 << 30
# JAX's file names in the cache directory: an entry `KEY-cache`, its last access `KEY-atime`
_ENTRY, _ATIME = "-cache", "-atime"


@functools.cache
def machine_key() -> str:
    """What a compiled program depends on beyond its own text, as a short directory name:
    the JAX and jaxlib versions and the processor XLA compiles for (its architecture and
    instruction-set features: `/proc/cpuinfo`'s flags on Linux). A cache directory named by
    it is never read by another JAX or another kind of processor: a mismatch is a miss (an
    empty directory), never a program built for other instructions."""
    features = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.split(":", 1)[0].strip() in ("flags", "Features"):
                    features = " ".join(sorted(line.split(":", 1)[1].split()))
                    break
    except OSError:
        pass
    features = features or platform.processor()
    text = repr((jax.__version__, jaxlib.__version__, platform.machine(), features))
    return f"jax{jax.__version__}-{hashlib.sha256(text.encode()).hexdigest()[:12]}"


def user_cache_root() -> Path:
    """`$XDG_CACHE_HOME/stewart_jax`, else `~/.cache/stewart_jax`."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "stewart_jax"


def use_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache (every compiled computation is kept, however
    fast it compiled) in `path`, default `STEWART_JAX_CACHE_DIR` or, under the user's cache
    directory (`$XDG_CACHE_HOME/stewart_jax`, `~/.cache/stewart_jax`), the folder of this
    JAX and processor (`machine_key`). The command line does this for every command. The
    directory is bounded (`CACHE_MAX_BYTES`, least recently used entries evicted; the
    exported-program store beside it `store.STORE_MAX_BYTES`) and locked around each read and
    write, so processes may share it. Returns the directory, or None when
    `STEWART_JAX_NO_CACHE=1` turns the cache off or the directory cannot be created (then it
    runs without one).

    Conventions:
        - Frame: No frame.
        - Units: No units.
        - Shape: No shape.
        - Paper: No equation (a runtime setting).
    """
    if store.cache_off():
        return None
    where = path if path is not None else os.environ.get("STEWART_JAX_CACHE_DIR")
    where = Path(where) if where is not None else user_cache_root() / machine_key()
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError:  # an unwritable home: run without the cache
        return None
    if _housekeeping_due(where):
        _adopt_unbounded_entries(where)
        store.prune(where / "programs")
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return where


HOUSEKEEPING_PERIOD_S = 3600.0  # how often a command scans the cache (a big one: 0.06 s)
_STAMP = ".housekept"


def _housekeeping_due(where: Path) -> bool:
    """Whether the cache directory's scans (`_adopt_unbounded_entries`, the store's
    `prune`) are due: at most once in `HOUSEKEEPING_PERIOD_S` (the stamp file's age), so
    a warm command does not list thousands of entries. JAX bounds its own entries on
    every write; the store may then exceed its bound by an hour's new programs."""
    stamp = where / _STAMP
    try:
        if 0.0 <= time.time() - stamp.stat().st_mtime < HOUSEKEEPING_PERIOD_S:
            return False  # (a stamp from the future, a skewed clock: due now)
    except OSError:  # none yet
        pass
    try:
        stamp.touch()
    except OSError:  # read-only: scan every time, as before
        pass
    return True


def _adopt_unbounded_entries(where: Path) -> None:
    """Give each entry an unbounded cache wrote (stewart_jax before 0.8, or JAX without a
    size) the last-access time a bounded one keeps beside it (`KEY-atime`, 8 bytes of
    nanoseconds, little-endian; its file's modification time): JAX's eviction reads it
    for every entry and, missing one, writes nothing more (a warning each compile)."""
    try:
        for entry in where.glob(f"*{_ENTRY}"):
            atime = entry.with_name(entry.name.removesuffix(_ENTRY) + _ATIME)
            if not atime.exists():
                atime.write_bytes(entry.stat().st_mtime_ns.to_bytes(8, "little"))
    except OSError:  # unreadable or read-only: JAX then warns and compiles as usual
        pass


# XLA:CPU's MLIR fusion emitters (jaxlib's default) spend most of a program's backend
# compile generating its kernels: the classic emitters compile a calibration's programs in
# about 0.4x the time and the design's step program in about 0.6x, and what they compile
# runs 20-37 % slower in the hot loops (FK over 1e5 leg sets, the study's trials as one
# program: benchmarks/emitters_results.md). So the classic emitters are for programs a
# command runs a few times, and for the batched ones measured to run as fast with them (the
# study's identification and scores, 0.12.5), not for FK's batched loops (the samplers, the
# studies' sampler, calibrate_batch's). XLA has since removed the option,
# and a program compiled with an option XLA does not know fails, so it is asked for only
# from the jaxlib releases it was checked in.
_CLASSIC_EMITTERS_JAXLIB = ((0, 7, 0), (0, 10, 2))  # jax>=0.7 needs jaxlib>=0.7


def _release(version: str) -> tuple[int, ...]:
    """`(major, minor, patch)` of a version string (`0.10.2`, `0.9.0.1`), `()` if unparsed."""
    match = re.match(r"(\d+)\.(\d+)\.(\d+)", version)
    return tuple(int(g) for g in match.groups()) if match else ()


def classic_emitters(jaxlib_version: str) -> dict:
    """The compiler option for XLA:CPU's classic fusion emitters, `{}` for a jaxlib outside
    the releases it was checked in."""
    release = _release(jaxlib_version)
    low, high = _CLASSIC_EMITTERS_JAXLIB
    return {"xla_cpu_use_fusion_emitters": False} if release and low <= release <= high else {}


FEW_RUNS = classic_emitters(jaxlib.__version__)

# Compiler options of the programs a command compiles once and runs a few times on small
# data (one calibration's fit, cross-validation, predicted error, the output-error solve):
# the classic emitters (`FEW_RUNS`), and LLVM at level 0: these compile in about 0.6x the
# time and run in milliseconds still. Batched and long-running programs keep LLVM's
# default level (calibrate_batch, the studies, the samplers' batched FK) and jaxlib's
# emitters, but for the study's scores (`FEW_RUNS`, as fast with the classic ones), its
# identification (`SEVERAL_RUNS`) and its sampler (`SAMPLER_RUNS`); design's step program
# and limit checks take `SEVERAL_RUNS`.
ONE_SHOT = {"xla_backend_optimization_level": 0, **FEW_RUNS}

# Compiler options of the programs a command runs tens to hundreds of times (design's step
# program and its exact checks; the study's identification, whose bits are the same at
# levels 1 to 3 since 0.12.6): the classic emitters and LLVM at level 1, which compiles
# them in 0.8x the default level's time (the step program 6.7-6.8 s against 8.4-9.2 s,
# the FK check 3.2-3.5 s against 4.2-4.7 s) and runs them as fast; level 0 compiles in
# half the time but runs 2-3x slower (docs/decisions.md, docs/benchmarks.md).
SEVERAL_RUNS = {"xla_backend_optimization_level": 1, **FEW_RUNS}

# Compiler options of the study's sampler (`studies.paper_trials._sample_trials`): jaxlib's
# own emitters (the classic ones run its batched FK 2x slower) and LLVM at level 1, which
# compiles it in 0.7-0.8x the default level's time (benchmarks/study_compile_results.md),
# runs it as fast, and gives the same bits (measured on 4 and 64 trials; a test).
SAMPLER_RUNS = {"xla_backend_optimization_level": 1}


# --- what the caches did in a command (`--verbose`) -----------------------------------


@dataclasses.dataclass
class _Counts:
    traced: int = 0
    traced_s: float = 0.0
    lowered_s: float = 0.0
    compiled: int = 0
    compiled_s: float = 0.0
    loaded: int = 0  # executables from the persistent cache
    loaded_s: float = 0.0
    misses: int = 0
    hit_pending: bool = False


_COUNTS = _Counts()
_LISTENING = []


def _on_duration(event, seconds, **_):
    c = _COUNTS
    if event == "/jax/core/compile/jaxpr_trace_duration":
        c.traced, c.traced_s = c.traced + 1, c.traced_s + seconds
    elif event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        c.lowered_s += seconds
    elif event == "/jax/core/compile/backend_compile_duration":  # a compile or a cache load
        if c.hit_pending:
            c.loaded, c.loaded_s, c.hit_pending = c.loaded + 1, c.loaded_s + seconds, False
        else:
            c.compiled, c.compiled_s = c.compiled + 1, c.compiled_s + seconds


def _on_event(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _COUNTS.hit_pending = True
    elif event == "/jax/compilation_cache/cache_misses":
        _COUNTS.misses += 1


def _entries(directory: Path | None) -> set[str]:
    if directory is None:
        return set()
    try:
        return {p.name for p in directory.glob(f"*{_ENTRY}")}
    except OSError:
        return set()


def _since(now, then) -> dict:
    """Each field of the counters `now` less its value in the snapshot `then`."""
    return {f.name: getattr(now, f.name) - getattr(then, f.name)
            for f in dataclasses.fields(now) if f.name not in ("hit_pending", "keys")}  # fmt: skip


class CompilationWatch:
    """What tracing, the exported-program store and the compilation cache did between the
    watch's creation and `summary()`: programs loaded from the store, executables loaded from the
    cache, programs compiled, functions traced, and the seconds each took.

    A cache that is on but loads nothing, while entries for the programs it missed were
    already on disk (JAX rejecting its own entries, e.g. jax#38445 on some CPUs), is found
    here: every miss writes an entry unless one exists, so misses beyond the entries
    written are rejections. `never_hits()` says so; the command line reports it once a
    cache directory (a marker file in it)."""

    def __init__(self, directory: Path | None):
        if not _LISTENING:
            jax.monitoring.register_event_duration_secs_listener(_on_duration)
            jax.monitoring.register_event_listener(_on_event)
            _LISTENING.append(True)
        self.directory = directory
        self._counts0 = dataclasses.replace(_COUNTS)
        self._store0 = dataclasses.replace(store.ACTIVITY)
        self._entries0 = _entries(directory)
        self._t0 = time.perf_counter()

    def summary(self) -> dict:
        """Counts and seconds since the watch began (a JSON-ready dict)."""
        c, s = _since(_COUNTS, self._counts0), _since(store.ACTIVITY, self._store0)
        written = len(_entries(self.directory) - self._entries0)
        return {
            "cache_directory": None if self.directory is None else str(self.directory),
            "programs_from_store": s["loaded"],
            "programs_from_store_s": s["loaded_s"],
            "executables_from_store": s["executables"],
            "executables_loaded_ahead": s["executables_ahead"],
            "executables_written": s["executables_written"],
            "executables_not_usable": s["executable_fallbacks"],
            "programs_exported": s["exported"],
            "programs_exported_s": s["exported_s"],
            "store_fallbacks": s["fallbacks"],
            "programs_not_storable": s["unstorable"],
            "executables_from_cache": c["loaded"],
            "executables_from_cache_s": c["loaded_s"],
            "compiled": c["compiled"],
            "compiled_s": c["compiled_s"],
            "traced": c["traced"],
            "traced_s": c["traced_s"],
            "lowered_s": c["lowered_s"],
            "cache_entries_written": written,
            "cache_rejected": max(0, c["misses"] - written) if self.directory is not None else 0,
            "wall_s": time.perf_counter() - self._t0,
        }

    @staticmethod
    def never_hits(summary: dict) -> bool:
        """Whether a summary shows a cache that rejected entries and loaded none."""
        return summary["cache_rejected"] > 0 and summary["executables_from_cache"] == 0


def describe_compilation(s: dict) -> str:
    """One line for `--verbose`."""
    where = s["cache_directory"] or "off"
    return (f"compilation: {s['programs_from_store']} programs from the store "
            f"({s['programs_from_store_s']:.2f} s; {s['executables_from_store']} as "
            f"executables, {s['executables_loaded_ahead']} of them loaded ahead, "
            f"{s['executables_written']} executables written, "
            f"{s['executables_not_usable']} not usable), {s['programs_exported']} exported "
            f"({s['programs_exported_s']:.2f} s), {s['store_fallbacks']} entries not usable, "
            f"{s['programs_not_storable']} not exportable, "
            f"{s['executables_from_cache']} executables from the cache "
            f"({s['executables_from_cache_s']:.2f} s), {s['compiled']} compiled "
            f"({s['compiled_s']:.2f} s), {s['traced']} functions traced "
            f"({s['traced_s']:.2f} s), lowering {s['lowered_s']:.2f} s; cache {where}")  # fmt: skip


NEVER_HITS_MARKER = "stewart_jax_never_hits_reported"


def report_never_hits_once(watch: CompilationWatch, summary: dict) -> str | None:
    """The note on a cache that is on but loads nothing, the first time a cache directory
    shows it (None otherwise, or once said)."""
    if watch.directory is None or not CompilationWatch.never_hits(summary):
        return None
    marker = watch.directory / NEVER_HITS_MARKER
    if marker.exists():
        return None
    try:
        marker.write_text("reported\n")
    except OSError:
        pass
    return (f"note: the compilation cache in {watch.directory} is on but loaded nothing: "
            f"{summary['cache_rejected']} programs compiled again though their entries "
            "were already there (JAX rejecting its own entries on this machine, e.g. "
            "jax#38445). Each command compiles in full; STEWART_JAX_NO_CACHE=1 stops writing "
            "the cache. (Said once for this directory.)")  # fmt: skip
