"""The exported-program store: a command's compiled programs without their tracing.

JAX's persistent compilation cache skips XLA's compile in a later process, not the tracing
and lowering in front of it (for a calibration about half of a warm run). A `stored_jit`
program is traced once per key, exported (`jax.export`, StableHLO) and written beside the
compilation cache (`<cache>/programs/`); a later process deserializes it and calls it, so
nothing is traced and its compile is a cache hit.

Beside each program the store keeps its compiled executable for this machine's device
(`<name>-<key>-<device key>.executable`, `jax.experimental.serialize_executable`): a later
process deserializes that and calls it, without lowering the StableHLO again or looking
it up in the compilation cache (on a warm `calibrate`, 0.04-0.16 s a program: the first
lowering of a process also builds MLIR's context). The device key holds what XLA compiled
it for beyond the program's text: `XLA_FLAGS`, the backend's platform version and the
device. An executable that does not load is not used: the program is loaded from its
StableHLO (or traced) as without one, and its executable written again.

The key holds the package version and a hash of its source, the JAX and jaxlib versions,
the backend, the x64 flag, the program's name, its static arguments and the structure,
shapes and dtypes of its array arguments. An entry that does not match (another version,
another source, a truncated or corrupt file) is not used: the program is traced as without
the store and the entry written again. Writes are atomic (a temporary file renamed), so a
concurrent writer leaves the old entry or the new one, never half of one. The store is on
exactly when the compilation cache is (`use_compilation_cache`; `STEWART_JAX_NO_CACHE=1`
turns both off). Inside another transformation (jit, vmap, grad: tracer arguments) a
stored program is the plain `jax.jit` it wraps.
"""

import collections
import dataclasses
import functools
import hashlib
import inspect
import os
import pickle
import time
import weakref
from pathlib import Path

import jax
import jax.export
import jaxlib
import numpy as np

from .._version import __version__
from . import executables
from .batching import in_trace

FORMAT = 1
MEMORY_ENTRIES = 256  # programs a process keeps deserialized (least recently used dropped)
# The store's bound on disk: entries of other source versions are never read again, so a
# cache kept across versions (a developer's, the test suite's) would only grow; past the
# bound the least recently used go first (a load touches its entry's modification time).
STORE_MAX_BYTES = 512 << 20


@dataclasses.dataclass
class StoreActivity:
    """What the store did in this process: programs `loaded` from disk, `exported` (traced
    and written), `fallbacks` (an entry on disk not usable: traced again), `unstorable`
    (programs that could not be exported: run as plain jit), with the seconds each took."""

    loaded: int = 0
    loaded_s: float = 0.0
    exported: int = 0
    exported_s: float = 0.0
    fallbacks: int = 0
    unstorable: int = 0
    # of `loaded`: the programs whose compiled executable was loaded (no lowering, no
    # compilation-cache lookup); executables written; executables on disk not usable
    executables: int = 0
    executables_ahead: int = 0  # of `executables`: loaded ahead, in a thread (a trail)
    executables_written: int = 0
    executable_fallbacks: int = 0
    # every key a stored program met in memory for the first time, in order: `(name,
    # statics {name: repr}, argument shapes [(path, shape, dtype)], "loaded" | "exported" |
    # "plain", the arguments' tree structure)`, for a compile audit
    # (`benchmarks/compile_audit.py`)
    keys: list = dataclasses.field(default_factory=list)


ACTIVITY = StoreActivity()
PROGRAMS = weakref.WeakSet()  # every stored program of the process (`forget_loaded`)


def forget_loaded() -> None:
    """Drop every program this process deserialized or exported (the next call reads the
    store again, as a fresh process would, and begins a trail: `executables.trail`)."""
    for program in list(PROGRAMS):
        program._memory.clear()
    executables.forget_trails()


def _deserialized(path: Path, device, device_key: str, key: str | None = None):
    """`(entry, compiled)`: the executable at `path` loaded on `device`; raises where it is
    not `key`'s for `device_key` (any key's for None) or does not load."""
    from jax.experimental import serialize_executable

    entry = _read_entry(path, key, "executable", device_key=device_key)
    compiled = serialize_executable.deserialize_and_load(
        entry["executable"], entry["in_tree"], entry["out_tree"],
        backend=device.client, execution_devices=[device])  # fmt: skip
    return entry, compiled


def _trail(root: Path, path: Path, device, device_key: str):
    """`executables.trail` of `root`, begun at the executable `path` where it is this
    process's first, loading ahead on `device`."""
    load = functools.partial(_deserialized, device=device, device_key=device_key)
    return executables.trail(root, path.name, device_key, load)


@functools.cache
def source_hash() -> str:
    """sha256 of the package's Python source (every module's path and bytes)."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def cache_off() -> bool:
    """`STEWART_JAX_NO_CACHE` set (not empty or 0): no compilation cache, no store."""
    return os.environ.get("STEWART_JAX_NO_CACHE", "") not in ("", "0")


def store_directory() -> Path | None:
    """`<compilation cache>/programs`, or None when the compilation cache is off."""
    if cache_off():
        return None
    cache = jax.config.jax_compilation_cache_dir
    return Path(cache) / "programs" if cache else None


def prune(directory: Path, max_bytes: int = STORE_MAX_BYTES) -> int:
    """Remove the least recently used entries (by modification time) of a store directory
    until it holds at most `max_bytes`; returns how many were removed. A concurrent reader of
    a removed entry finds none and traces its program again."""
    try:
        entries = [(p.stat(), p) for pattern in ("*.program", "*.executable", "*.trail")
                   for p in directory.glob(pattern)]  # fmt: skip
    except OSError:
        return 0
    total = sum(st.st_size for st, _ in entries)
    removed = 0
    for st, p in sorted(entries, key=lambda e: e[0].st_mtime_ns):
        if total <= max_bytes:
            break
        try:
            p.unlink()
        except OSError:
            continue
        total -= st.st_size
        removed += 1
    return removed


def _spec(leaf) -> jax.ShapeDtypeStruct:
    dtype = getattr(leaf, "dtype", None)
    return jax.ShapeDtypeStruct(np.shape(leaf), dtype if dtype is not None else
                                jax.numpy.asarray(leaf).dtype)  # fmt: skip


def _placed(leaves: list) -> list:
    """`leaves` all committed to one device: the device of those already committed (the
    outputs of earlier programs), else the default one, where `jit` would put them (this
    process's first device: `jax.devices()[0]` is process 0's in a multi-process run). A
    program called once with fresh (uncommitted) arrays and then with its own outputs
    otherwise lowers two shardings, and compiles twice (seen: the design's step program,
    14 s a time) and keeps two cache entries. Leaves on several devices stay as they are."""
    committed = [isinstance(x, jax.Array) and x.committed for x in leaves]
    if all(committed):
        return leaves
    devices = set().union(*(x.devices() for x, c in zip(leaves, committed) if c))
    if len(devices) > 1:
        return leaves
    if devices:
        device = devices.pop()
    else:  # as `jit` chooses: the default device (a device or a platform), else this
        default = jax.config.jax_default_device  # process's first (multi-process: its own)
        device = (default if isinstance(default, jax.Device) else
                  jax.local_devices(backend=default)[0] if isinstance(default, str) else
                  jax.local_devices()[0])  # fmt: skip
    fresh = iter(jax.device_put([x for x, c in zip(leaves, committed) if not c], device))
    return [x if c else next(fresh) for x, c in zip(leaves, committed)]


def _touch(*paths: Path) -> None:
    """Mark entries used now (their modification time: `prune` goes least recent first)."""
    for path in paths:
        try:
            os.utime(path)
        except OSError:
            pass


def _read_entry(path: Path, key: str | None, body: str, **expected) -> dict:
    """The store entry at `path`; raises where it is not this key's (another format, key
    or `expected` field, or its `body` bytes not matching their checksum: truncated). Any
    key's for `key` None (checked by the caller)."""
    entry = pickle.loads(path.read_bytes())
    if not (entry["format"] == FORMAT and key in (None, entry["key"])
            and all(entry[k] == v for k, v in expected.items())
            and hashlib.sha256(entry[body]).hexdigest() == entry["sha256"]):  # fmt: skip
        raise ValueError("not this program's entry")
    return entry


class TopLevelJit:
    """`jax.jit(fun, static_argnames=..., compiler_options=...)` for top-level calls; inside
    another program's trace the same jit without the options (XLA takes compiler options on
    top-level programs only: a nested jit's are the outer program's)."""

    def __init__(self, fun, static_argnames=(), compiler_options=None):
        self.jitted = jax.jit(fun, static_argnames=static_argnames,
                              compiler_options=compiler_options)  # fmt: skip
        self.nested = (jax.jit(fun, static_argnames=static_argnames)
                       if compiler_options else self.jitted)  # fmt: skip

    def __call__(self, *args, **kwargs):
        return (self.nested if in_trace((args, kwargs)) else self.jitted)(*args, **kwargs)


class StoredProgram:
    """A `jax.jit` program whose top-level calls go through the store (`stored_jit`)."""

    def __init__(self, fun, static_argnames=(), compiler_options=None, name=None):
        self.fun = fun
        # a partial's bound keywords are static arguments (keyed by their repr); its bound
        # positional arguments would be in no key, so there must be none
        bound = fun.keywords if isinstance(fun, functools.partial) else {}
        if isinstance(fun, functools.partial) and fun.args:
            raise TypeError("stored_jit of a partial takes bound keywords only")
        self.static_argnames = tuple(static_argnames) + tuple(bound)
        self.compiler_options = compiler_options
        inner = fun.func if isinstance(fun, functools.partial) else fun
        if getattr(inner, "__closure__", None):  # what it captured would be in no key
            raise TypeError(f"stored_jit of a closure ({inner.__qualname__}): pass what it "
                            "captures as (static) arguments or a partial's keywords")  # fmt: skip
        self.name = name or f"{inner.__module__}.{inner.__qualname__}"
        # (not `program`: `RowBucketed` copies this `__dict__` and has a `program` of its own)
        self._top = TopLevelJit(fun, self.static_argnames, compiler_options)
        self.jitted = self._top.jitted
        self._memory = collections.OrderedDict()  # key -> _Entry, or None (plain jit)
        self._signature = inspect.signature(fun)
        PROGRAMS.add(self)
        functools.update_wrapper(self, inner)

    def __getattr__(self, attr):  # lower, trace, eval_shape, clear_cache: the jit's own
        return getattr(self.jitted, attr)

    def key(self, statics: dict, in_tree, leaves) -> str:
        specs = [(tuple(s.shape), str(s.dtype)) for s in map(_spec, leaves)]
        text = repr((FORMAT, __version__, source_hash(), jax.__version__,
                     jaxlib.__version__, jax.default_backend(),
                     bool(jax.config.jax_enable_x64), self.name,
                     sorted((k, repr(v)) for k, v in statics.items()), str(in_tree),
                     specs))  # fmt: skip
        return hashlib.sha256(text.encode()).hexdigest()

    def __call__(self, *args, **kwargs):
        root = store_directory()
        if root is None or in_trace((args, kwargs)):  # no store, or inside a transformation
            return self._top(*args, **kwargs)
        bound = self._signature.bind(*args, **kwargs)
        bound.apply_defaults()
        arguments = dict(bound.arguments)  # by name, the static ones apart
        statics = {k: arguments.pop(k) for k in self.static_argnames if k in arguments}
        leaves, in_tree = jax.tree.flatten(arguments)
        key = self.key(statics, in_tree, leaves)
        placed = _placed(leaves)
        device = executables.device_of(placed)
        device_key = executables.device_key(device)
        met = key in self._memory  # (else its executable for this device was just tried)
        if not met:
            paths = [jax.tree_util.keystr(p) for p, _ in
                     jax.tree_util.tree_flatten_with_path(arguments)[0]]  # fmt: skip
            shapes = [(p, tuple(np.shape(x)), str(_spec(x).dtype))
                      for p, x in zip(paths, leaves)]  # fmt: skip
            ACTIVITY.keys.append((self.name, {k: repr(v) for k, v in statics.items()}, shapes,
                                  None, str(in_tree)))  # fmt: skip
            entry = self._load_executable(root, key, device, device_key)
            if entry is None:
                entry = self._load(root, key) or self._export(root, key, statics, in_tree,
                                                               leaves)  # fmt: skip
            self._memory[key] = entry
            how = "loaded" if entry and entry.loaded else "exported" if entry else "plain"
            ACTIVITY.keys[-1] = ACTIVITY.keys[-1][:3] + (how,) + ACTIVITY.keys[-1][4:]
            while len(self._memory) > MEMORY_ENTRIES:
                self._memory.popitem(last=False)
        self._memory.move_to_end(key)
        entry = self._memory[key]
        if entry is None:  # could not be exported: the plain program
            return self.jitted(*args, **kwargs)
        if met and device_key is not None and device_key not in entry.compiled:
            loaded = self._load_executable(root, key, device, device_key)  # another device's
            if loaded is not None:
                entry.compiled.update(loaded.compiled)
                entry.unchecked |= loaded.unchecked
        if device_key is None or device_key not in entry.compiled:
            if not self._compile_for(root, key, statics, in_tree, leaves, entry, placed, device,
                                     device_key):  # fmt: skip
                return self.jitted(*args, **kwargs)
        compiled = entry.compiled.get(device_key)  # None: not compiled apart, the jit
        if compiled is not None and device_key in entry.unchecked:
            # an executable from disk runs once under watch: one that fails (a kernel it
            # lacks) is removed, and the program's StableHLO is compiled instead
            entry.unchecked.discard(device_key)
            try:
                return jax.tree.unflatten(entry.out_tree,
                                          jax.block_until_ready(compiled(*placed)))  # fmt: skip
            except jax.errors.JaxRuntimeError:
                ACTIVITY.executable_fallbacks += 1
                self._executable_path(root, key, device_key).unlink(missing_ok=True)
                del entry.compiled[device_key]
                if not self._compile_for(root, key, statics, in_tree, leaves, entry, placed,
                                         device, device_key):  # fmt: skip
                    return self.jitted(*args, **kwargs)
                compiled = entry.compiled[device_key]
        call = compiled if compiled is not None else entry.jitted
        return jax.tree.unflatten(entry.out_tree, call(*placed))

    def _compile_for(self, root: Path, key: str, statics, in_tree, leaves, entry, placed,
                     device, device_key) -> bool:  # fmt: skip
        """Compile the entry's program for this device (`device_key`; None: left to the
        jit), first giving an entry loaded as an executable alone its program (loaded, or
        traced and exported). False where there is none (the plain jit then)."""
        if entry.jitted is None:
            again = self._load(root, key, count=False) or self._export(root, key, statics,
                                                                       in_tree, leaves)  # fmt: skip
            if again is None:
                return False
            entry.jitted = again.jitted
        if device_key is not None:
            entry.compiled[device_key] = self._compiled(root, key, entry, placed, device,
                                                        device_key)  # fmt: skip
        return True

    def _path(self, root: Path, key: str) -> Path:
        return root / f"{self.name.rsplit('.', 1)[-1].strip('_')}-{key[:40]}.program"

    def _executable_path(self, root: Path, key: str, device_key: str) -> Path:
        return root / f"{self._path(root, key).stem}-{device_key}.executable"

    def _callable(self, exported):
        return jax.jit(exported.call, compiler_options=self.compiler_options)

    def _compiled(self, root: Path, key: str, entry, placed: list, device, device_key: str):
        """The entry's program compiled for `device` (a compilation-cache hit where JAX
        has it), its executable written to the store; None where it cannot be (the jit
        is called instead)."""
        sharding = jax.sharding.SingleDeviceSharding(device)
        specs = [jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding)
                 for s in map(_spec, placed)]  # fmt: skip
        try:
            with executables.CacheBytes() as seen:
                compiled = entry.jitted.lower(*specs).compile()
        except Exception:  # e.g. what the lowering for explicit specs does not take
            return None
        try:
            data, in_tree, out_tree = executables.serialized(compiled, seen)
            body = pickle.dumps({"format": FORMAT, "key": key, "device_key": device_key,
                                 "in_tree": in_tree, "out_tree": out_tree, "executable": data,
                                 "program_out_tree": entry.out_tree,
                                 "sha256": hashlib.sha256(data).hexdigest()})  # fmt: skip
            path = self._executable_path(root, key, device_key)
            executables.write_atomic(path, body)
            ACTIVITY.executables_written += 1
            _trail(root, path, device, device_key).visit(path.name)
        except Exception:  # no intact executable to keep, a full disk: kept in memory only
            pass
        return compiled

    def _load_executable(self, root: Path, key: str, device, device_key: str | None):
        """The program's executable for `device` from the store, or None."""
        if device_key is None:
            return None
        path = self._executable_path(root, key, device_key)
        if not path.exists():
            return None
        t0 = time.perf_counter()
        _touch(path, self._path(root, key))  # (its program too: they are used together)
        trail = _trail(root, path, device, device_key)
        ahead = trail.take(path.name)
        try:
            entry, compiled = (ahead.result() if ahead is not None else
                               _deserialized(path, device, device_key, key))  # fmt: skip
            if entry["key"] != key:
                raise ValueError("not this program's executable")
        except Exception:  # truncated, corrupt, not loadable here: the program instead
            ACTIVITY.executable_fallbacks += 1
            return None
        trail.visit(path.name)
        ACTIVITY.loaded += 1
        ACTIVITY.executables += 1
        ACTIVITY.executables_ahead += ahead is not None
        ACTIVITY.loaded_s += time.perf_counter() - t0
        return _Entry(entry["program_out_tree"], loaded=True, compiled={device_key: compiled},
                      unchecked={device_key})  # fmt: skip

    def _load(self, root: Path, key: str, count: bool = True):
        path = self._path(root, key)
        if not path.exists():
            return None
        t0 = time.perf_counter()
        _touch(path)
        try:
            entry = _read_entry(path, key, "exported")
            exported = jax.export.deserialize(bytearray(entry["exported"]))
            out = _Entry(entry["out_tree"], loaded=True, jitted=self._callable(exported))
        except Exception:  # truncated, corrupt, another format: trace it again
            ACTIVITY.fallbacks += 1
            return None
        if count:  # (not for the program of an executable already counted as loaded)
            ACTIVITY.loaded += 1
            ACTIVITY.loaded_s += time.perf_counter() - t0
        return out

    def _export(self, root: Path, key: str, statics: dict, in_tree, leaves):
        t0 = time.perf_counter()
        box = []

        def flat(*flat_args):
            arguments = jax.tree.unflatten(in_tree, flat_args)
            out_leaves, out_tree = jax.tree.flatten(self.fun(**arguments, **statics))
            box.append(out_tree)
            return out_leaves

        flat.__name__ = flat.__qualname__ = self.__wrapped__.__name__  # as the plain jit's
        try:
            exported = jax.export.export(jax.jit(flat))(*map(_spec, leaves))
            data = exported.serialize()
        except Exception:  # host callbacks, effects: not exportable, run as plain jit
            ACTIVITY.unstorable += 1
            return None  # (tried again by the next process: the failure may be this one's)
        body = bytes(data)
        entry = {"format": FORMAT, "key": key, "name": self.name, "out_tree": box[-1],
                 "exported": body, "sha256": hashlib.sha256(body).hexdigest()}  # fmt: skip
        try:
            executables.write_atomic(self._path(root, key), pickle.dumps(entry))
        except OSError:  # a full or read-only disk: used in memory only
            pass
        ACTIVITY.exported += 1
        ACTIVITY.exported_s += time.perf_counter() - t0
        return _Entry(box[-1], jitted=self._callable(exported))


@dataclasses.dataclass
class _Entry:
    """A stored program in memory: its output structure, the jit of its exported program
    (any device; None when only its executable was loaded), its compiled executables by
    device key (None: compiled by the jit alone) and those loaded from disk not yet run."""

    out_tree: object
    loaded: bool = False
    jitted: object = None
    compiled: dict = dataclasses.field(default_factory=dict)
    unchecked: set = dataclasses.field(default_factory=set)  # loaded, not yet run


def stored_jit(fun=None, *, static_argnames=(), compiler_options=None):
    """`jax.jit(fun, static_argnames=..., compiler_options=...)` whose top-level calls go
    through the exported-program store (see the module). Usable as a decorator.

    Conventions:
        - Frame: No frame.
        - Units: No units.
        - Shape: As `fun`.
        - Paper: No equation (a runtime mechanism).
    """
    if fun is None:
        return functools.partial(stored_jit, static_argnames=static_argnames,
                                 compiler_options=compiler_options)  # fmt: skip
    return StoredProgram(fun, static_argnames, compiler_options)
