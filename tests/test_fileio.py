"""Atomic output: nothing half-written, unwritable targets are one-line argument errors."""
from __future__ import annotations

import pytest

from nhgen.cli import main
from nhgen.errors import ArgumentError
from nhgen.fileio import atomic_write_text, atomic_write_tree, check_writable, write_json


def test_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "old")
    atomic_write_text(p, "new")
    assert p.read_text() == "new"
    assert [q.name for q in tmp_path.iterdir()] == ["a.txt"]   # no temporaries left


def test_tree_write_failure_leaves_old_files(tmp_path):
    (tmp_path / "a.txt").write_text("old a")
    blocker = tmp_path / "sub"
    blocker.write_text("a file where a directory is needed")
    with pytest.raises(ArgumentError):
        atomic_write_tree({tmp_path / "a.txt": "new a", blocker / "b.txt": "new b"}, "--out")
    assert (tmp_path / "a.txt").read_text() == "old a"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.txt", "sub"]


def test_unrenderable_json_writes_nothing(tmp_path):
    p = tmp_path / "r.json"
    with pytest.raises(ValueError):
        write_json(p, {"x": float("nan")})      # NaN is not JSON: refused before writing
    assert not p.exists()


@pytest.mark.parametrize("target", ["/proc/nhgen-test.json", "/dev/null/x.json"])
def test_unwritable_target_is_an_argument_error(target):
    with pytest.raises(ArgumentError) as err:
        check_writable(target, "--json")
    assert str(err.value).startswith("--json: ")


def test_simulate_fails_fast_on_unwritable_json(capsys):
    rc = main(["simulate", "robot-coordinate", "--json", "/proc/nhgen-test.json"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--json" in err
