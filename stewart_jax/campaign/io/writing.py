"""Writing outputs atomically (a temporary file in the same directory, then a rename), so an
interrupted write leaves no partial file; the output directory checked first."""

import os
import tempfile
from pathlib import Path

from .parsing import InputError

# --- writing ----------------------------------------------------------------------------


def check_output_directory(path: str | os.PathLike) -> Path:
    """`path` as a Path when files can be written in it: an existing directory, or a new
    one whose parent exists; else an `InputError` naming it."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    if not out.exists() and not out.parent.is_dir():
        raise InputError(f"{out}: parent directory {out.parent} does not exist")
    return out


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` (UTF-8) to `path` via a temporary file in the same directory and a
    rename."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` via a temporary file in the same directory and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, _file_mode(path))  # mkstemp makes 0600; give a normal file's mode
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _file_mode(path: Path) -> int:
    """The mode for a new version of `path`: the old file's, or 0666 less the umask."""
    try:
        return path.stat().st_mode & 0o777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask
