"""File helpers shared by every writer in crowdfm: atomic writes, stale temporary files, hashes, output folders.

    atomic_write(path, lambda tmp: np.savez(tmp, ...))   # write a temporary file beside `path`, then rename
    write_json_atomic(path, obj)                          # the same for JSON
    remove_stale_temporaries(folder)                      # temporaries of writers that died mid-write
    file_sha256(path)                                     # hex digest, DataError naming the file if unreadable
    ensure_output_dir(path, "out")                        # an existing or new writable folder, else ConfigError

A temporary file is ``.NAME.PID.tmp`` in the folder of ``NAME``: the same file system (so `os.replace` is
atomic), one name per writing process (two processes never share one), and a name that tells whether its writer
is still alive. A failed write removes its temporary file; a killed writer leaves it behind, and
`remove_stale_temporaries` deletes it once that process is gone.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any, Callable

from crowdfm.errors import ConfigError, DataError

_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp$")


def temp_path(path: str | os.PathLike) -> Path:
    """The temporary file of `path` for this process: ``.NAME.PID.tmp`` in the same folder."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def _interrupt_behind(exc: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt (Ctrl-C, or the CLI's SIGTERM subclass) that `exc` replaced while it was being handled,
    if any. A writer's cleanup can raise over the interrupt: torch.save's zip writer, interrupted mid-write, fails
    on exit with "unexpected pos"; the caller should still see the stop, not that error."""
    if isinstance(exc, KeyboardInterrupt):
        return None  # the interrupt itself: raised as it is
    seen, cause = set(), exc.__context__
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return cause
        seen.add(id(cause))
        cause = cause.__context__
    return None


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any], fsync: bool = False) -> Path:
    """Call write(tmp) for this process's temporary file beside `path`, then rename it onto `path` (os.replace):
    readers see the old file or the new one, never half of one. The folder is created if needed; on any
    failure (an exception, KeyboardInterrupt) the temporary file is removed and `path` is left as it was. An
    interrupt that the writer's own cleanup turned into another error is raised as the interrupt.
    `fsync`: flush the file and the folder entry to disk as well (survives a power cut, not only a kill)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        write(tmp)
        if fsync:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        interrupt = _interrupt_behind(exc)
        if interrupt is not None:
            raise interrupt from None
        raise
    if fsync:
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return path


def write_text_atomic(path: str | os.PathLike, text: str, fsync: bool = False) -> Path:
    """`text` into `path`, atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text), fsync=fsync)


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 1, fsync: bool = False) -> Path:
    """`obj` as JSON into `path`, atomically; the text is made first, so an object that is not JSON fails before
    any file is touched."""
    return write_text_atomic(path, json.dumps(obj, indent=indent) + ("\n" if indent is not None else ""), fsync)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(folder: str | os.PathLike) -> list[str]:
    """Delete the temporary files in `folder` whose writer is gone: ``.NAME.PID.tmp`` of a process that no
    longer runs, and ``*.tmp`` without a process id (older writers). Returns the names deleted, sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = []
    for p in folder.glob("*.tmp"):
        m = _TEMP.match(p.name)
        if (m is None or not _alive(int(m["pid"]))) and p.is_file():
            p.unlink(missing_ok=True)
            stale.append(p.name)
    return sorted(stale)


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of the file's bytes; DataError naming the file when it cannot be read."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as e:
        raise DataError(f"cannot read {path}: {e.strerror or e}") from None
    return h.hexdigest()


def ensure_output_dir(path: str | os.PathLike, name: str = "out") -> Path:
    """The folder `path`, created with its parents if missing; ConfigError naming the option `name` and the path
    when it is a file, lies under a file, or cannot be written (checked by writing a probe file)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{name} {str(path)!r} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"{name} {str(path)!r}: cannot create the folder: {e.strerror or e}") from None
    probe = temp_path(path / "write_probe")
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ConfigError(f"{name} {str(path)!r} is not writable: {e.strerror or e}") from None
    return path
