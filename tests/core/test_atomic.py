"""afp.atomic: what a failing or killed writer leaves behind (nothing), and storage errors as UserErrors."""

from __future__ import annotations

import errno
import os
import subprocess
import sys

import pytest

from afp.atomic import (
    DiskFullError,
    UnwritableError,
    atomic_write_bytes,
    atomic_write_with,
    remove_stale_temps,
    storage_errors,
)
from afp.errors import UserError


def test_a_write_that_hits_enospc_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "index.json"
    atomic_write_bytes(target, b"old")

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(b"half of the new")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(DiskFullError, match=r"no space left on the device to write .*index.json") as e:
        atomic_write_with(target, write)
    assert isinstance(e.value, UserError) and isinstance(e.value, OSError) and "\n" not in str(e.value)
    assert target.read_bytes() == b"old" and os.listdir(tmp_path) == ["index.json"]


def test_a_killed_writer_leaves_the_old_file_and_a_removable_temporary(tmp_path):
    target = tmp_path / "data.bin"
    atomic_write_bytes(target, b"old")
    code = ("import os, sys; from afp.atomic import atomic_write_with\n"
            "def w(tmp):\n    open(tmp, 'wb').write(b'partial'); os.kill(os.getpid(), 9)\n"
            f"atomic_write_with({str(target)!r}, w)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert r.returncode == -9
    assert target.read_bytes() == b"old"
    leftovers = [p for p in os.listdir(tmp_path) if p != "data.bin"]
    assert len(leftovers) == 1 and leftovers[0].startswith(".data.bin.")
    assert remove_stale_temps(tmp_path, (".data.bin.",)) and os.listdir(tmp_path) == ["data.bin"]


def test_an_output_path_under_a_file_is_an_unwritable_user_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(UnwritableError, match="part of the path is a file"):
        atomic_write_bytes(tmp_path / "file" / "run" / "config.yaml", b"x")
    assert (tmp_path / "file").read_text() == "x"


def test_other_errors_pass_through_unchanged():
    with pytest.raises(KeyError):
        with storage_errors("/x"):
            raise KeyError("k")
