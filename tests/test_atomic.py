"""radarslam.atomic: a file appears under its final name complete, or not at all."""

from __future__ import annotations

import errno
import os
import stat

import pytest

from radarslam import atomic


@pytest.fixture(params=["unnamed", "named"])
def kind(request, monkeypatch):
    if request.param == "named":
        monkeypatch.setattr(atomic, "_anonymous_file", lambda folder: None)
    return request.param


def test_a_failed_write_leaves_no_file_and_the_old_one_intact(tmp_path, kind):
    target = tmp_path / "map.pgm"
    target.write_bytes(b"old")
    with pytest.raises(atomic.OutputError, match=r"map\.pgm: could not write: no space left on device") as info:
        with atomic.AtomicOutput(target) as out, open(out.tmp, "wb") as fh:
            fh.write(b"half of it")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert info.value.disk_full
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.pgm"]


def test_a_committed_file_has_the_umask_mode_and_no_temporary_is_left(tmp_path, kind):
    old = os.umask(0o027)
    try:
        atomic.write_text(tmp_path / "a.json", "{}\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o640
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_an_unnamed_temporary_is_invisible_while_it_is_written(tmp_path):
    out = atomic.AtomicOutput(tmp_path / "chunk.npz")
    with open(out.tmp, "wb") as fh:
        fh.write(b"x" * 1000)
    if out._fd is None:
        pytest.skip("this filesystem has no O_TMPFILE")
    assert list(tmp_path.iterdir()) == []  # a kill now would leave nothing
    out.commit()
    assert (tmp_path / "chunk.npz").read_bytes() == b"x" * 1000
