"""Result files: checked before any computation, written atomically, JSON without NaN.

Every result file (JSON, JSON Lines, npz, Markdown, PNG, recordings) goes through ``atomic_write`` or
``atomic_file``: the data is written to a temporary file in the same folder, flushed to disk, then renamed
over the destination (``os.replace``, atomic on POSIX). A write that fails half-way (disk full, a file size
limit, Ctrl-C) leaves the previous file as it was and no temporary file behind.

``output_path`` checks a destination before the work that produces it starts: not a directory, the right
extension (a missing one is added, so the name printed is the real one), a folder that exists or can be
made, and in which a file can actually be created (checked by creating and removing one).
"""

from __future__ import annotations

import contextlib
import gzip
import json
import math
import os
import signal
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

_UMASK = os.umask(0o022)
os.umask(_UMASK)


class OutputError(ValueError):
    """An output path that cannot be written; the message names the flag, the path and what is allowed."""


def output_path(path: str | Path, suffixes: str | tuple[str, ...], flag: str = "--out") -> Path:
    """The file ``path`` will be written as, checked now: raises ``OutputError`` if it cannot be.

    Args:
        path: the destination given by the user.
        suffixes: allowed extensions (the first is added when ``path`` has none), e.g. ``".json"``.
        flag: how the user gave it, for the message.
    Returns:
        The path with its extension; its folder exists afterwards (created if needed).
    """
    allowed = (suffixes,) if isinstance(suffixes, str) else tuple(suffixes)
    p = Path(path).expanduser()
    if str(path) == "" or p.name in ("", ".", ".."):
        raise OutputError(f"{flag} {str(path)!r} is not a file name; give a file such as out{allowed[0]}")
    if p.is_dir():
        raise OutputError(
            f"{flag} {str(path)!r} is a directory; give a file inside it, e.g. {p / ('out' + allowed[0])}"
        )
    if p.suffix == "":
        p = p.with_name(p.name + allowed[0])
        if p.is_dir():
            raise OutputError(f"{flag} {str(p)!r} is a directory; give a file name ending in {allowed[0]}")
    elif p.suffix.lower() not in allowed:
        raise OutputError(f"{flag} {str(path)!r} must end in {' or '.join(allowed)} (or have no extension)")
    if p.exists() and not p.is_file():
        raise OutputError(f"{flag} {str(p)!r} exists and is not a regular file")
    output_dir(p.parent, flag)
    return p


def output_dir(path: str | Path, flag: str = "--out-dir") -> Path:
    """A folder results go into, checked now: created if missing; ``OutputError`` if no file can be made in it."""
    d = Path(path).expanduser()
    if d.exists() and not d.is_dir():
        raise OutputError(f"{flag} {str(path)!r} is a file, not a directory")
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=d, prefix=".probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(f"{flag}: cannot write files in {str(d)!r} ({e.strerror or e})") from None
    return d


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` for writing; on success it replaces ``path``, on any
    exception (including KeyboardInterrupt) it is removed and ``path`` is left as it was."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise OutputError(f"cannot write {path}: {e.strerror or e}") from None
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the mode a plain open() would
        os.replace(tmp, path)
    except OSError as e:  # disk full, a file size limit, ...: say which file, and that the old one stands
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise OutputError(f"cannot write {path}: {e.strerror or e}; any earlier {path.name} is unchanged") from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically (see ``atomic_file``)."""
    with atomic_file(path, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
    return Path(path)


def save_figure(fig, path: str | Path, **kw) -> Path:
    """``fig.savefig`` (matplotlib) to ``path`` atomically, in the format its extension names (default png)."""
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    with atomic_file(path) as f:
        fig.savefig(f, format=fmt, **kw)
    return Path(path)


def finite_json(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float replaced by None (JSON null), recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy scalars and arrays
        return finite_json(obj.tolist())
    return obj


def dumps(obj: Any, **kw) -> str:
    """Strict JSON (no NaN / Infinity tokens: non-finite numbers become null)."""
    return json.dumps(finite_json(obj), allow_nan=False, **kw)


def write_json(path: str | Path, obj: Any, **kw) -> Path:
    """``obj`` as strict JSON (``dumps``), written atomically."""
    return atomic_write(path, dumps(obj, **kw) + "\n")


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) until the block ends, then raise KeyboardInterrupt if one came: a short
    write (one JSON line) is never cut in half. Does nothing outside the main thread."""
    try:
        old = signal.getsignal(signal.SIGINT)
        caught: list[int] = []
        signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    except ValueError:  # not the main thread: signals are not delivered here anyway
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if caught and callable(old):
        old(signal.SIGINT, None)


def append_jsonl(path: str | Path, obj: Any) -> None:
    """Append one strict-JSON line to ``path`` and flush it to disk (Ctrl-C is held while writing)."""
    line = dumps(obj) + "\n"
    with sigint_deferred(), open(path, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | Path) -> list[Any]:
    """The objects of a JSON Lines file (gzip-compressed if its name ends in .gz); a last line cut short (a killed
    writer) is ignored."""
    path = Path(path)
    raw = path.read_bytes()
    lines = (gzip.decompress(raw) if path.suffix == ".gz" else raw).decode("utf-8").splitlines()
    out = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise OutputError(f"{path}: line {i + 1} is not JSON; the file is damaged") from None
    return out
