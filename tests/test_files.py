"""The one writer: a file or folder appears whole or not at all; readers give one-line errors."""
import hashlib

import pytest

from rimr.simulator.errors import RimrError
from rimr.simulator.files import (atomic_file, atomic_folder, read_json, read_toml, sha256_file, temporary_name,
                                  write_json, write_text)


def test_atomic_file_replaces_on_success_and_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "a.txt"
    write_text(target, "old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_file(target) as tmp:
            assert tmp.parent == tmp_path and tmp != target
            tmp.write_text("half")
            raise KeyboardInterrupt
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
    with atomic_file(target) as tmp:
        tmp.write_text("new")
        assert target.read_text() == "old"  # nothing under the final name until the block ends
    assert target.read_text() == "new" and not temporary_name(target).exists()
    write_json(tmp_path / "b.json", {"b": 1, "a": [2]}, sort_keys=True)
    assert (tmp_path / "b.json").read_text() == '{"a": [2], "b": 1}\n'


def test_atomic_folder(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ValueError):
        with atomic_folder(out) as tmp:
            (tmp / "x").write_text("x")
            raise ValueError("stop")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with atomic_folder(out) as tmp:
        (tmp / "x").write_text("x")
        assert not out.exists()
    assert (out / "x").read_text() == "x"
    with pytest.raises(RimrError, match="out: already exists"):
        with atomic_folder(out):
            pass
    with pytest.raises(ValueError):  # a failed replacement keeps the old folder
        with atomic_folder(out, replace=True) as tmp:
            raise ValueError("stop")
    assert (out / "x").read_text() == "x"
    with atomic_folder(out, replace=True) as tmp:
        (tmp / "y").write_text("y")
    assert sorted(p.name for p in out.iterdir()) == ["y"] and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_readers_name_the_file_and_digest(tmp_path):
    (tmp_path / "bad.toml").write_text("a = [")
    (tmp_path / "bad.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(RimrError, match=r"bad.toml: not valid TOML"):
        read_toml(tmp_path / "bad.toml")
    with pytest.raises(RimrError, match=r"bad.json: not valid JSON"):
        read_json(tmp_path / "bad.json")
    data = bytes(range(256)) * 5000
    (tmp_path / "blob").write_bytes(data)
    assert sha256_file(tmp_path / "blob") == hashlib.sha256(data).hexdigest()


def test_constraints_compare_installed_versions_with_the_pins(tmp_path):
    from rimr.simulator.provenance import CONSTRAINTS_FILE, constraint_differences, read_constraints
    pins = tmp_path / "constraints.txt"
    pins.write_text("# comment\nnumpy==2.0.0  # why\ntorch==2.13.0\nscipy>=1\n")
    assert read_constraints(pins) == {"numpy": "2.0.0", "torch": "2.13.0"}
    assert constraint_differences({"numpy": "2.0.1", "torch": "2.13.0+cpu", "h5py": "3"}, pins) == \
        ["numpy 2.0.1 (pinned 2.0.0)"]
    # the shipped file pins every library the pyproject names
    import tomllib
    project = tomllib.loads((CONSTRAINTS_FILE.parent / "pyproject.toml").read_text())["project"]
    named = project["dependencies"] + [d for ds in project["optional-dependencies"].values() for d in ds]
    names = {d.split(">")[0].split("=")[0].split("[")[0].strip().lower() for d in named} - {"rimr"}
    assert names <= set(read_constraints())
