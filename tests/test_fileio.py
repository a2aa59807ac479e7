"""ferl.fileio: the atomic writer and the safetensors header check."""

from __future__ import annotations

import json
import os
import stat

import pytest
import torch
from safetensors.torch import save

from ferl.fileio import safetensors_metadata, write_atomic


def test_write_atomic_replaces_the_file_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "sub" / "a.json"
    assert write_atomic(path, b"old") == path
    write_atomic(path, b"new")
    assert path.read_bytes() == b"new"
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.json"]


def test_write_atomic_sets_the_mode_when_asked(tmp_path):
    a = write_atomic(tmp_path / "a", b"x")
    b = write_atomic(tmp_path / "b", b"x", mode=0o644)
    assert stat.S_IMODE(os.stat(a).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(b).st_mode) == 0o644


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary_file(tmp_path):
    path = tmp_path / "a.bin"
    write_atomic(path, b"old")
    with pytest.raises(TypeError):
        write_atomic(path, "not bytes")  # type: ignore[arg-type]
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


class Bad(ValueError):
    pass


def _file(fmt: str = "ferl.x", version: str = "1.2") -> bytes:
    return save({"w": torch.zeros(2)}, metadata={"format": fmt, "schema_version": version})


def test_safetensors_metadata_of_a_good_file(tmp_path):
    meta = safetensors_metadata(_file(), tmp_path / "f", "ferl.x", "1.0", "x file", Bad)
    assert meta == {"format": "ferl.x", "schema_version": "1.2"}


@pytest.mark.parametrize("data, match", [
    (b"abc", r"truncated or not a x file \(3 bytes\)"),
    ((10**6).to_bytes(8, "little") + b"{}", r"header of 1000000 bytes, file of 10"),
    ((4).to_bytes(8, "little") + b"\xff\xfe{}", "no safetensors header"),
    (_file("other"), "format is 'other', expected 'ferl.x'"),
    (_file(version="2.0"), r"schema_version '2.0' is not supported \(this reader: 1.0\)"),
])
def test_safetensors_metadata_names_the_file_and_the_problem(tmp_path, data, match):
    with pytest.raises(Bad, match=match) as exc:
        safetensors_metadata(data, tmp_path / "f.safetensors", "ferl.x", "1.0", "x file", Bad)
    assert str(tmp_path / "f.safetensors") in str(exc.value)


def test_a_json_header_without_metadata_is_not_of_the_format(tmp_path):
    body = json.dumps({"w": {"dtype": "F32", "shape": [0], "data_offsets": [0, 0]}}).encode()
    with pytest.raises(Bad, match="format is None"):
        safetensors_metadata(len(body).to_bytes(8, "little") + body, tmp_path / "f", "ferl.x", "1.0", "x file", Bad)
