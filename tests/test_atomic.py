"""`cover.atomic`: a failed writer leaves the old file and no temp file; a finished one replaces it in one step."""

import os
import stat

import numpy as np
import pytest

from cover.atomic import atomic_path, write_bytes_atomic, write_text_atomic


def test_a_failed_writer_leaves_the_old_file_and_no_temp_file(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="disk full"), atomic_path(target) as tmp:
        tmp.write_text("half of the new")
        raise RuntimeError("disk full")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_a_finished_writer_replaces_the_file_and_keeps_the_suffix(tmp_path):
    target = tmp_path / "nested" / "arrays.npz"  # the folder is created
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp.suffix == ".npz" and tmp != target
        np.savez(tmp, x=np.arange(3))  # numpy would append ".npz" to a name without that suffix
    assert np.load(target)["x"].tolist() == [0, 1, 2]
    assert [p.name for p in target.parent.iterdir()] == ["arrays.npz"]


def test_written_files_get_the_umask_permissions_not_mkstemps_0600(tmp_path):
    umask = os.umask(0o022)
    try:
        path = write_bytes_atomic(tmp_path / "a.bin", b"\x00\x01")
    finally:
        os.umask(umask)
    assert path.read_bytes() == b"\x00\x01"
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_text_is_written_as_utf8(tmp_path):
    path = write_text_atomic(tmp_path / "t.txt", "π0 → CoVer")
    assert path.read_bytes() == "π0 → CoVer".encode()
