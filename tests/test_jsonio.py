"""rigs.jsonio: one JSON converter and one reader with one-line errors."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from rigs.errors import RigError
from rigs.jsonio import read_json, to_jsonable


@dataclass
class _D:
    a: float
    b: tuple


def test_to_jsonable_covers_the_types_we_write():
    doc = to_jsonable({"f": Fraction(1, 125), "nan": math.nan, "inf": np.float32("inf"),
                       "i": np.int64(3), "arr": np.arange(3, dtype=np.uint8),
                       "p": Path("a/b"), "d": _D(1.5, (np.float64(2.0),)), 4: b"\x01\xff",
                       "s": {1}})
    assert doc == {"f": "1/125", "nan": None, "inf": None, "i": 3, "arr": [0, 1, 2],
                   "p": "a/b", "d": {"a": 1.5, "b": [2.0]}, "4": "01ff", "s": [1]}
    assert type(doc["i"]) is int
    json.dumps(doc, allow_nan=False)


def test_read_json_reads_an_object(tmp_path):
    p = tmp_path / "x.json"
    p.write_text('{"a": [1, 2]}')
    assert read_json(p) == {"a": [1, 2]}


@pytest.mark.parametrize("content, match", [
    (None, "no such scene"),
    (b"{", "not valid JSON"),
    (b"\xff\xfe", "not UTF-8"),
    (b"[1]", "expected a JSON object"),
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    (b'{"n": ' + b"9" * 5000 + b"}", "scene"),
])
def test_read_json_failures_are_one_line(tmp_path, content, match):
    p = tmp_path / "s.json"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(RigError, match=match) as e:
        read_json(p, error=RigError, what="scene")
    assert "\n" not in str(e.value) and str(p) in str(e.value)


def test_read_json_refuses_what_is_not_a_small_regular_file(tmp_path):
    with pytest.raises(RigError, match="not a regular file"):
        read_json("/dev/zero", error=RigError)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(RigError, match="not a regular file"):
        read_json(fifo, error=RigError)
    with pytest.raises(RigError, match="not a regular file"):
        read_json(tmp_path, error=RigError)
    big = tmp_path / "big.json"
    big.write_text('{"a": "' + "x" * 2000 + '"}')
    with pytest.raises(RigError, match="limit"):
        read_json(big, error=RigError, max_bytes=1000)
