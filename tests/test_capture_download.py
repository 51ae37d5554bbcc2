"""capture.download: the one download path of `capture shoot` and the session runner —
resumed after a lost link, retried on a wrong size, never a half-written file."""

from __future__ import annotations

import hashlib
from types import SimpleNamespace

from capture.download import download_object, object_ext
from capture.errors import DisconnectedError
from capture.hashing import HashingWriter, sha256_file

DATA = bytes(range(256)) * 40  # 10240 bytes


class FakeCamera:
    """Serves DATA; ``cut_at``: the link drops once after that many bytes; ``extra``: bytes
    appended to every download (a camera whose ObjectInfo lies about the size)."""

    def __init__(self, cut_at=None, extra=b"", size=len(DATA), fmt=0x3811):
        self.cut_at, self.extra, self.size, self.fmt = cut_at, extra, size, fmt
        self.offsets = []

    def object_info(self, handle):
        return SimpleNamespace(compressed_size=self.size, format=self.fmt)

    def download(self, handle, sink, *, offset=0, progress=None, size=None):
        self.offsets.append(offset)
        body = DATA[offset:] + self.extra
        if self.cut_at is not None and offset < self.cut_at:
            sink.write(body[: self.cut_at - offset])
            self.cut_at = None
            raise DisconnectedError("cable pulled", received=self.cut_at, expected=size)
        sink.write(body)
        if progress:
            progress(offset + len(body), size)


def info(size=len(DATA), fmt=0x3811):
    return SimpleNamespace(compressed_size=size, format=fmt)


def test_lost_link_resumes_from_the_bytes_on_disk(tmp_path):
    cam, lost = FakeCamera(cut_at=3000), []
    d = download_object(lambda attempt: cam, 7, info(), tmp_path / "f.dng", attempts=3,
                        lost=lambda exc, n: lost.append(n))
    assert d.ok and d.size == len(DATA) and d.sha256 == hashlib.sha256(DATA).hexdigest()
    assert lost == [3000] and cam.offsets == [0, 3000]
    assert (tmp_path / "f.dng").read_bytes() == DATA
    assert sha256_file(tmp_path / "f.dng") == (d.sha256, len(DATA))
    assert [p.name for p in tmp_path.iterdir()] == ["f.dng"]


def test_wrong_size_is_retried_then_given_up_leaving_nothing(tmp_path):
    cam, said = FakeCamera(extra=b"junk"), []
    d = download_object(lambda attempt: cam, 7, info(), tmp_path / "f.dng", attempts=2,
                        say=lambda m, level: said.append(level))
    assert not d.ok and "ObjectInfo says 10240" in d.reason and d.error is None
    assert said == ["warning", "warning"] and cam.offsets == [0, 0]
    assert list(tmp_path.iterdir()) == []


def test_object_changed_while_away_is_not_downloaded(tmp_path):
    cams = [FakeCamera(cut_at=100), FakeCamera(size=5)]
    d = download_object(lambda attempt: cams[attempt - 1], 7, info(), tmp_path / "f.dng",
                        attempts=3)
    assert not d.ok and "changed while the camera was away" in d.reason
    assert list(tmp_path.iterdir()) == []


def test_links_that_keep_dropping_give_up_with_the_last_error(tmp_path):
    class Flaky(FakeCamera):
        def download(self, handle, sink, **kw):
            raise DisconnectedError("gone")

    d = download_object(lambda attempt: Flaky(), 7, info(), tmp_path / "f.dng", attempts=2)
    assert not d.ok and isinstance(d.error, DisconnectedError) and "failed 2 times" in d.reason
    assert list(tmp_path.iterdir()) == []


def test_extensions_are_ours():
    assert object_ext(0x3811) == "dng"
    assert object_ext(0xB0FF) == "fmtb0ff" and object_ext(0x3801) == "jpg"


def test_hashing_writer_counts_and_hashes(tmp_path):
    with open(tmp_path / "x", "wb") as f:
        w = HashingWriter(f)
        assert w.write(b"abc") == 3 and w.write(memoryview(b"def")) == 3
    assert w.written == 6 and w.hexdigest() == hashlib.sha256(b"abcdef").hexdigest()
