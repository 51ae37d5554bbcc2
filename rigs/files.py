"""Files a user hands us: only regular files below a size cap, one-line errors.

:func:`rigs.jsonio.read_json` applies this rule to JSON; this module gives it to every other
input — rig files (TOML), meshes (PLY/OBJ), EXR images — so that ``/dev/zero``, a FIFO, a
directory or a multi-gigabyte file is refused before a byte is read, never hangs and never
fills the memory:

- :func:`check_input_file` — stat the path (never opening it, so a FIFO cannot block) and
  return its size, or raise the caller's error naming the file and the reason.
- :func:`read_input_bytes` — open without blocking, check the opened file (not only the
  name), read at most ``max_bytes``.
- :func:`size_limit` — a size cap from an environment variable (``UNLIGHT_MAX_MESH_BYTES``
  …), with a default; a malformed value is an error, not silently the default.
"""

from __future__ import annotations

import os
import stat

from rigs.errors import UnlightError

#: rig files are a few kilobytes
MAX_RIG_BYTES = 4 * 1024 * 1024
#: meshes (PLY/OBJ): large scans are hundreds of megabytes; override with UNLIGHT_MAX_MESH_BYTES
MAX_MESH_BYTES = 2 * 1024 ** 3
#: EXR inputs (photos, env maps, albedo); override with UNLIGHT_MAX_EXR_BYTES
MAX_EXR_BYTES = 2 * 1024 ** 3


def size_limit(env_var: str, default: int, *, error: type[UnlightError] = UnlightError) -> int:
    """``int(os.environ[env_var])`` (bytes; suffixes K, M, G, T accepted) or ``default``."""
    raw = os.environ.get(env_var, "").strip()
    if not raw:
        return default
    mult = {"K": 1024, "M": 1024 ** 2, "G": 1024 ** 3, "T": 1024 ** 4}
    num, unit = (raw[:-1], raw[-1].upper()) if raw[-1].upper() in mult else (raw, "")
    try:
        value = int(float(num) * mult.get(unit, 1))
    except (ValueError, OverflowError):
        raise error(f"{env_var}={raw!r}: expected a size in bytes (e.g. 4G)") from None
    if value <= 0:
        raise error(f"{env_var}={raw!r}: expected a positive size")
    return value


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _check_stat(src: str, st: os.stat_result, what: str, max_bytes: int,
                error: type[UnlightError]) -> int:
    if not stat.S_ISREG(st.st_mode):
        kind = _kind(st.st_mode)
        raise error(f"{src}: {what} is {kind}" + ("" if kind.startswith("not") else ", not a regular file"))
    if st.st_size > max_bytes:
        raise error(f"{src}: {what} is {st.st_size} bytes, more than the {max_bytes}-byte limit")
    return int(st.st_size)


def check_input_file(path: str | os.PathLike[str], *, error: type[UnlightError] = UnlightError,
                     what: str = "file", max_bytes: int) -> int:
    """The size of ``path``, a regular file of at most ``max_bytes`` bytes.

    Raises
    ------
    error
        One line ``<path>: <what> ...``: missing, unreadable, not a regular file (a
        directory, FIFO, device), or larger than ``max_bytes``.
    """
    src = os.fspath(path)
    try:
        st = os.stat(src)
    except FileNotFoundError:
        raise error(f"{src}: no such {what}") from None
    except OSError as exc:
        raise error(f"{src}: cannot read {what}: {exc.strerror or exc}") from None
    size = _check_stat(src, st, what, max_bytes, error)
    if not os.access(src, os.R_OK):
        raise error(f"{src}: cannot read {what}: permission denied")
    return size


def read_input_bytes(path: str | os.PathLike[str], *, error: type[UnlightError] = UnlightError,
                     what: str = "file", max_bytes: int) -> bytes:
    """The bytes of ``path``, a regular file of at most ``max_bytes`` bytes.

    The file is opened with ``O_NONBLOCK`` (a FIFO does not wait for a writer) and the
    *opened* file is checked, so a path swapped after a check cannot slip through.
    """
    src = os.fspath(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(src, flags)
    except FileNotFoundError:
        raise error(f"{src}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{src}: {what} is a directory, not a regular file") from None
    except OSError as exc:
        raise error(f"{src}: cannot read {what}: {exc.strerror or exc}") from None
    try:
        _check_stat(src, os.fstat(fd), what, max_bytes, error)
        chunks: list[bytes] = []
        total = 0
        while total <= max_bytes:
            b = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not b:
                break
            chunks.append(b)
            total += len(b)
    except OSError as exc:
        raise error(f"{src}: cannot read {what}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if total > max_bytes:
        raise error(f"{src}: {what} is more than the {max_bytes}-byte limit")
    return b"".join(chunks)
