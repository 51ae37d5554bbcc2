"""sha256 of frames on the way in and on disk: one writer, one file hash.

Public objects
--------------
- :class:`HashingWriter` — a file-like sink that writes through, hashes and counts (the count
  is where a resumed download continues)
- :func:`sha256_file` — a file's sha256 and size, read in 1 MiB blocks
"""

from __future__ import annotations

import hashlib
import os
from typing import IO, Any

BLOCK = 1 << 20


class HashingWriter:
    """Writes through to ``f``, hashing and counting the bytes.

    Parameters
    ----------
    f : binary file
        The real file (for a frame: the temporary file of :func:`rigs.atomic.atomic_open`).

    Attributes
    ----------
    written : int
        Bytes written so far.
    """

    def __init__(self, f: IO[bytes]):
        self.f = f
        self._sha = hashlib.sha256()
        self.written = 0

    def write(self, data: Any) -> int:
        mv = memoryview(data)
        self._sha.update(mv)
        self.f.write(mv)
        self.written += len(mv)
        return len(mv)

    def flush(self) -> None:
        self.f.flush()

    def hexdigest(self) -> str:
        """The sha256 of everything written, as hex."""
        return self._sha.hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> tuple[str, int]:
    """The sha256 (hex) and size in bytes of the file at ``path``.

    Raises
    ------
    OSError
        The file cannot be read.
    """
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        while b := f.read(BLOCK):
            h.update(b)
            n += len(b)
    return h.hexdigest(), n
