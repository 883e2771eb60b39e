"""The compiled executables the exported-program store keeps beside its programs
(`numerics.store`): which device and settings an executable is for, jaxlib's LAPACK kernels
started before one is loaded, and the bytes of a compile as jax's compilation cache read
or wrote them (never an executable serialized again: XLA:CPU's copy of a deserialized one
lacks its kernels), and the executables a command used after its first loaded ahead in a
thread by a later process that starts with the same one (`trail`)."""

import concurrent.futures
import functools
import hashlib
import io
import json
import os
import tempfile
import threading
from pathlib import Path

import jax


def device_of(leaves: list):
    """The one device all `leaves` are committed to (after `_placed`), else None."""
    devices = set()
    for x in leaves:
        if not (isinstance(x, jax.Array) and x.committed):
            return None
        devices |= x.devices()
        if len(devices) > 1:
            return None
    return devices.pop() if devices else None


# The jax releases `CacheBytes` was checked in (it reads jax's compilation cache through
# `compilation_cache`'s module functions); outside them no executable is kept.
EXECUTABLES_JAX = ((0, 10, 2), (0, 10, 2))


def jax_release() -> tuple[int, ...]:
    parts = jax.__version__.split(".")[:3]
    return tuple(int(p) for p in parts) if all(p.isdigit() for p in parts) else ()


def device_key(device) -> str | None:
    """What an executable for `device` was compiled for beyond its program's text, as far
    as this process can change it (`XLA_FLAGS`, the platform's version, the device, the
    devices' count, the host processor's features: `cache.machine_key`; the program's
    compiler options are in its source), or None: no executable is kept (a multi-process
    run, where devices are not this process's alone, or a jax outside
    `EXECUTABLES_JAX`)."""
    low, high = EXECUTABLES_JAX
    if device is None or not low <= jax_release() <= high or not lapack_ready():
        return None
    return _device_key_of(device)


@functools.cache
def lapack_ready() -> bool:
    """jaxlib's CPU LAPACK kernels given their routines (scipy's), which lowering a program
    with a LAPACK call does (`prepare_lapack_call`) and a process that only loads
    executables never does: run without it, such an executable's first LAPACK call
    dereferences a null routine (a segfault, seen in a notebook that imported scipy before
    stewart_jax, so that `_config`'s own start of the kernels was skipped). False where
    jax's initialiser is not there: no executable is kept or loaded then."""
    try:
        from jax._src.lax.linalg import initialize_lapack

        initialize_lapack()  # (a no-op once started: `_config.LAPACK_SHORTCUT`, a lowering)
    except Exception:
        return False
    return True


@functools.cache
def _device_key_of(device) -> str | None:
    from .cache import machine_key

    if jax.process_count() > 1:
        return None
    text = repr((os.environ.get("XLA_FLAGS", ""), device.client.platform_version,
                 device.platform, device.device_kind, device.id, jax.device_count(),
                 machine_key()))  # fmt: skip
    return hashlib.sha256(text.encode()).hexdigest()[:16]


_COLLECTING = threading.local()  # this thread's open `CacheBytes` lists
_HOOKED = []  # the compilation cache's functions, wrapped once (`_hook`)
_HOOK_LOCK = threading.Lock()


def _hook() -> None:
    """Wrap `compilation_cache`'s read and write of executables, once per process: each
    passes through, and appends what it read or wrote to the calling thread's open
    `CacheBytes` lists (none open: nothing kept)."""
    from jax._src import compilation_cache as cc

    with _HOOK_LOCK:
        if _HOOKED:
            return
        get0, put0 = cc.get_executable_and_time, cc.put_executable_and_time

        def get(cache_key, compile_options, backend, executable_devices):
            out = get0(cache_key, compile_options, backend, executable_devices)
            if out[0] is not None and getattr(_COLLECTING, "lists", None):
                try:
                    raw = cc.decompress_executable(cc._get_cache(backend).get(cache_key))
                    data = cc.extract_executable_and_time(raw)[0]
                except Exception:
                    return out
                for seen in _COLLECTING.lists:
                    seen.append((out[0], data))
            return out

        def put(cache_key, module_name, executable, backend, compile_time):
            put0(cache_key, module_name, executable, backend, compile_time)
            if getattr(_COLLECTING, "lists", None):
                try:
                    data = backend.serialize_executable(executable)
                except Exception:
                    return
                for seen in _COLLECTING.lists:
                    seen.append((executable, data))

        cc.get_executable_and_time, cc.put_executable_and_time = get, put
        _HOOKED.append(True)


class CacheBytes:
    """While open, the serialized executables that JAX's compilation cache reads or writes
    in this thread, as `[(LoadedExecutable, bytes)]`: the bytes JAX itself keeps and loads.
    (XLA:CPU cannot serialize again an executable it deserialized: the copy lacks its
    kernels' code and fails when run, `Function ... not found`. So a program compiled from
    a cache hit is kept as the cache entry's own bytes.) Through `compilation_cache`'s
    module functions (`_hook`), checked in jax 0.10.2 (`EXECUTABLES_JAX`)."""

    def __enter__(self):
        _hook()
        self.seen = []
        _COLLECTING.lists = [*getattr(_COLLECTING, "lists", []), self.seen]
        return self.seen

    def __exit__(self, *exc):
        _COLLECTING.lists = [x for x in _COLLECTING.lists if x is not self.seen]
        return False


def serialized(compiled, seen) -> tuple[bytes, object, object]:
    """`jax.experimental.serialize_executable.serialize(compiled)`, with the executable's
    bytes those the compilation cache read or wrote for it (`CacheBytes`); raises where
    there are none, or where the compiled program holds another executable."""
    from jax.experimental import serialize_executable

    unloaded = compiled._executable._unloaded_executable
    ours = [data for executable, data in seen if executable is unloaded.xla_executable]
    mutable = getattr(unloaded, "mut", None)
    if len(ours) != 1 or compiled._params.const_args or (mutable and mutable.in_mut):
        raise ValueError("no executable bytes of the cache's for this program")

    class Pickler(serialize_executable._JaxPjrtPickler):
        def persistent_id(self, obj):
            if obj is unloaded.xla_executable:
                return ("exec", ours[0])
            pid = super().persistent_id(obj)
            if pid is not None and pid[0] == "exec":
                raise ValueError("another executable in the program")
            return pid

    args_info_flat, in_tree = jax.tree_util.tree_flatten(compiled.args_info)
    with io.BytesIO() as file:
        Pickler(file).dump((unloaded, args_info_flat, compiled._no_kwargs))
        return file.getvalue(), in_tree, compiled.out_tree




def write_atomic(path: Path, data: bytes) -> None:
    """`data` written to `path` through a temporary file renamed: a concurrent reader finds
    the old file or the new one, never half of one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# --- loading ahead ----------------------------------------------------------------------

_TRAILS = {}  # store directory -> this process's `_Trail` of it
_TRAILS_LOCK = threading.Lock()
TRAIL_NAMES = 16  # a trail names at most this many executables (a command uses 2 to 10)


class _Trail:
    """The executables of one store directory that this process used (loaded or wrote)
    after its first one, the anchor, kept in `<anchor's stem>.trail` (their file names, in
    order): a later process whose first executable is the same anchor loads the ones named
    there in a thread of their own while it loads and runs the anchor (XLA deserializes
    without the GIL: a warm `calibrate`'s two executables, 0.1-0.2 s each, load side by
    side). The names are only a guess at what the process will call: each loaded ahead is
    used where the process asks for that file, and checked against its key then; the
    others cost the thread's time only."""

    def __init__(self, root: Path, anchor: str, device_key: str, load):
        self.root, self.anchor = root, anchor
        self.path = root / f"{Path(anchor).stem}.trail"
        self._lock = threading.Lock()
        try:
            previous = json.loads(self.path.read_text())
            os.utime(self.path)  # (used: `prune` goes least recently used first)
        except (OSError, ValueError):  # none yet, or unreadable: nothing to load ahead
            previous = []
        self.previous = ([n for n in previous if isinstance(n, str) and len(n) < 200]
                         if isinstance(previous, list) else [])[:TRAIL_NAMES]  # fmt: skip
        self.names = []
        ahead = [n for n in dict.fromkeys(self.previous)
                 if n != anchor and Path(n).name == n and n.endswith(f"-{device_key}.executable")
                 and (root / n).exists()]  # fmt: skip
        self.ahead = {n: concurrent.futures.Future() for n in ahead}
        if ahead:
            threading.Thread(target=self._load_all, args=(list(self.ahead.items()), load),
                             name="stewart-jax-load-ahead").start()  # fmt: skip

    def _load_all(self, items, load) -> None:
        main = threading.main_thread()
        for name, future in items:
            if not main.is_alive():  # the interpreter is ending: nobody will ask
                future.cancel()
                continue
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(load(self.root / name))
            except BaseException as e:  # (reported where the process asks for it)
                future.set_exception(e)

    def take(self, name: str):
        """The `Future` of `name` loaded ahead (its `load`'s result), or None: none, or
        not begun yet (then never: the caller loads it at once rather than wait behind
        the names before it)."""
        with self._lock:
            future = self.ahead.pop(name, None)
        return None if future is None or future.cancel() else future

    def visit(self, name: str) -> None:
        """Record `name` used; the trail file is written where this process's names so far
        are not the start of the recorded ones."""
        with self._lock:
            if name == self.anchor or name in self.names or len(self.names) >= TRAIL_NAMES:
                return
            self.names.append(name)
            if self.names == self.previous[: len(self.names)]:
                return
            self.previous = list(self.names)
            data = json.dumps(self.names).encode()
        try:
            write_atomic(self.path, data)
        except OSError:  # a full or read-only disk: no loading ahead next time
            pass


def trail(root: Path, name: str, device_key: str, load) -> _Trail:
    """This process's trail of the store directory `root`, begun at `name` (the anchor)
    where this is its first executable: then the executables the last process begun at
    `name` used after it start loading, `load(path)` each, in a thread."""
    with _TRAILS_LOCK:
        if root not in _TRAILS:
            try:
                _TRAILS[root] = _Trail(root, name, device_key, load)
            except Exception:  # an odd trail file, no thread to start: no loading ahead
                _TRAILS[root] = _NoTrail()
        return _TRAILS[root]


class _NoTrail:
    """A store directory's trail where none could be begun: nothing loaded ahead, none
    recorded."""

    def take(self, name: str):
        return None

    def visit(self, name: str) -> None:
        pass


def forget_trails() -> None:
    """Forget this process's trails (the next executable begins one, as in a new process)."""
    with _TRAILS_LOCK:
        _TRAILS.clear()


def _after_fork_in_child() -> None:
    """A forked child has its parent's trails without their loading thread (and maybe a
    lock another thread held): it begins its own."""
    global _TRAILS_LOCK
    _TRAILS_LOCK = threading.Lock()
    _TRAILS.clear()


os.register_at_fork(after_in_child=_after_fork_in_child)
