"""JSON in and out, one way for every stage.

- :func:`to_jsonable` — make a value JSON-safe: dataclasses and mappings recursively, numpy
  scalars and arrays to Python numbers and lists, NaN/±inf to ``None`` (JSON has neither),
  exposure :class:`~fractions.Fraction` to its photographer's string (``"1/125"``),
  :class:`~pathlib.Path` to ``str``, bytes to hex, dates to ISO 8601.
- :func:`read_json` — read a JSON file a user handed us: only a regular file below a size
  cap (never ``/dev/zero`` or a FIFO; :mod:`rigs.files` holds that rule), and every failure
  — missing, unreadable, not UTF-8, not JSON, nested too deep, an integer too long to parse,
  the wrong top-level type — is one line naming the file, raised as the caller's error class.

Writes go through :func:`rigs.atomic.atomic_write_json`, which refuses NaN: pass values
through :func:`to_jsonable` first.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from fractions import Fraction
from typing import Any

from rigs.errors import UnlightError

#: the largest JSON file :func:`read_json` reads by default (scene, session, camera, sun
#: files are kilobytes to a few megabytes; a journal is read line by line elsewhere)
MAX_JSON_BYTES = 64 * 1024 * 1024


def to_jsonable(x: Any) -> Any:
    """Return ``x`` as plain JSON types (dict, list, str, int, float, bool, None).

    Non-finite floats become ``None``; an object of a type not listed in the module
    docstring is returned unchanged (``json.dumps`` then names it).
    """
    if x is None or isinstance(x, (str, bool)):
        return x
    if isinstance(x, int):
        return int(x)
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Fraction):
        from rigs.exposure import format_exposure

        return format_exposure(x)
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in x]
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: to_jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    if isinstance(x, (bytes, bytearray)):
        return bytes(x).hex()
    # numpy without importing it: scalars have .item(), arrays .tolist()
    if hasattr(x, "tolist") and hasattr(x, "dtype"):
        return to_jsonable(x.tolist())
    if hasattr(x, "isoformat"):
        return x.isoformat()
    return x


def read_json(path: str | os.PathLike[str], *, error: type[UnlightError] = UnlightError,
              what: str = "JSON file", expect: type | tuple[type, ...] | None = dict,
              max_bytes: int = MAX_JSON_BYTES) -> Any:
    """Read and parse the JSON file ``path``.

    Parameters
    ----------
    path : path-like
        The file; it must be a regular file of at most ``max_bytes`` bytes.
    error : subclass of UnlightError
        The class raised on any failure, so the caller's stage names the fault.
    what : str
        What the file is ("scene", "camera JSON"), for the message.
    expect : type or tuple of types or None
        The required type of the top-level value (default: an object); None accepts any.
    max_bytes : int
        Size cap.

    Raises
    ------
    error
        One line: ``<path>: <what>: <reason>``.
    """
    from rigs.files import read_input_bytes  # the one rule for files a user hands us

    src = os.fspath(path)
    data = read_input_bytes(path, error=error, what=what, max_bytes=max_bytes)
    try:
        doc = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise error(f"{src}: {what} is not UTF-8 text (byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise error(f"{src}: {what} is not valid JSON: {exc.msg} at line {exc.lineno} "
                    f"column {exc.colno}") from None
    except RecursionError:
        raise error(f"{src}: {what} is nested too deeply") from None
    except ValueError as exc:  # e.g. an integer longer than Python's digit limit
        raise error(f"{src}: {what}: {exc}") from None
    if expect is not None and not isinstance(doc, expect):
        names = " or ".join(t.__name__ for t in (expect if isinstance(expect, tuple) else (expect,)))
        want = {"dict": "a JSON object", "list": "a JSON array"}.get(names, names)
        raise error(f"{src}: {what}: expected {want} at the top level, got {type(doc).__name__}")
    return doc
