"""smdnets.files: the one atomic writer (temporary file beside the target, fsync, rename)."""

from __future__ import annotations

import json
import os
import stat

import pytest

from smdnets import files


def test_bytes_text_and_json_round_trip(tmp_path):
    assert files.atomic_write_bytes(tmp_path / "a" / "b.bin", b"\x00\x01") == tmp_path / "a/b.bin"
    assert (tmp_path / "a" / "b.bin").read_bytes() == b"\x00\x01"  # folder created
    files.atomic_write_text(tmp_path / "t.txt", "é\r\n")
    assert (tmp_path / "t.txt").read_bytes() == "é\r\n".encode()  # no newline translation
    files.atomic_write_json(tmp_path / "j.json", {"b": 1, "a": (2, 3)})
    assert (tmp_path / "j.json").read_text() == '{\n  "a": [\n    2,\n    3\n  ],\n  "b": 1\n}\n'
    files.atomic_write_json(tmp_path / "k.json", {"b": 1, "a": 2}, indent=1)
    assert (tmp_path / "k.json").read_text() == '{\n "a": 2,\n "b": 1\n}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "j.json", "k.json", "t.txt"]


def test_mode_is_that_of_a_plain_open(tmp_path):
    old = os.umask(0o027)
    try:
        files.atomic_write_bytes(tmp_path / "f", b"x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "f").stat().st_mode) == 0o640


def test_failure_keeps_the_previous_file_and_names_the_folder(tmp_path, monkeypatch):
    files.atomic_write_text(tmp_path / "f.txt", "old")

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match=r"no space left on the device of .* while writing f\.txt"):
        files.atomic_write_text(tmp_path / "f.txt", "new")
    monkeypatch.undo()
    assert (tmp_path / "f.txt").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]

    def interrupted(f):
        f.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        files.atomic_write(tmp_path / "f.txt", interrupted)
    assert (tmp_path / "f.txt").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]


def test_unwritable_target_names_its_folder(tmp_path):
    (tmp_path / "file").write_text("a file, not a folder")
    with pytest.raises(OSError, match=f"the folder {tmp_path / 'file'} exists, is writable"):
        files.atomic_write_bytes(tmp_path / "file" / "x.bin", b"x")


def test_stale_temporaries_are_removed_only_when_asked(tmp_path):
    stale = tmp_path / ".f.json.123.dead.tmp"  # what a writer killed mid-write leaves
    other = tmp_path / ".g.json.123.dead.tmp"
    stale.write_bytes(b"partial")
    other.write_bytes(b"partial")
    files.atomic_write_json(tmp_path / "f.json", [1])
    assert stale.exists()
    files.atomic_write_json(tmp_path / "f.json", [2], remove_stale=True)
    assert not stale.exists() and other.exists()
    assert json.loads((tmp_path / "f.json").read_text()) == [2]


def test_to_numpy_detaches_moves_and_converts():
    import numpy as np
    import torch

    from smdnets.arrays import to_numpy

    t = torch.tensor([1.5, -2.0], requires_grad=True)
    a = to_numpy(t * 2)
    assert a.dtype == np.float32 and a.tolist() == [3.0, -4.0]
    b = to_numpy(torch.tensor([0.5, 3.0], dtype=torch.bfloat16), np.float64)
    assert b.dtype == np.float64 and b.tolist() == [0.5, 3.0]
    assert to_numpy([[1, 2]], np.float64).shape == (1, 2)
    x = np.arange(3)
    assert to_numpy(x) is x  # an array of the right dtype is not copied
