"""Atomic local writes: a failed write leaves the previous file and no temporary behind."""

from __future__ import annotations

import os
import stat

import pytest

from omnipq.atomic import write_atomically, write_text_atomically


def test_a_write_that_fails_midway_leaves_the_previous_file_whole(tmp_path):
    target = tmp_path / "result.json"
    write_text_atomically(target, '{"f1": 0.3}')

    def half_then_crash(f):
        f.write(b'{"f1": 0.')
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError, match="killed mid-write"):
        write_atomically(target, half_then_crash)
    assert target.read_text() == '{"f1": 0.3}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_a_new_file_gets_the_umask_permissions_and_its_folder(tmp_path):
    umask = os.umask(0o022)
    try:
        write_text_atomically(tmp_path / "new" / "scan.txt", "x")
    finally:
        os.umask(umask)
    mode = stat.S_IMODE((tmp_path / "new" / "scan.txt").stat().st_mode)
    assert mode == 0o644  # readable by the other users of a shared scan store
    assert (tmp_path / "new" / "scan.txt").read_text() == "x"
