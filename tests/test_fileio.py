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


# --------------------------------------------------------------------------- issue 18, defect 1
import os
import signal
import socket
import stat as _stat

from nhgen import fileio
from nhgen.fileio import (JOURNAL, atomic_write_bytes, check_output_paths, recover_tree,
                          stray_temporaries)


def _special_paths(tmp_path):
    """A symlink to a regular file, a dangling symlink, a FIFO, a socket, a directory, a device."""
    target = tmp_path / "target.json"
    target.write_text("keep")
    (tmp_path / "link.json").symlink_to(target)
    (tmp_path / "dangling.json").symlink_to(tmp_path / "nowhere.json")
    os.mkfifo(tmp_path / "fifo.json")
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(tmp_path / "sock.json"))
    (tmp_path / "dir.json").mkdir()
    return sock, ["link.json", "dangling.json", "fifo.json", "sock.json", "dir.json"]


def _tree_state(root):
    out = {}
    for p in sorted(root.rglob("*")):
        st = os.lstat(p)
        out[str(p.relative_to(root))] = (_stat.S_IFMT(st.st_mode), st.st_ino,
                                        p.read_bytes() if _stat.S_ISREG(st.st_mode) else None)
    return out


@pytest.mark.parametrize("writer", ["bytes", "json", "tree", "check"])
def test_non_regular_output_is_refused_and_left_alone(tmp_path, writer):
    sock, names = _special_paths(tmp_path)
    try:
        before = _tree_state(tmp_path)
        for name in names:
            p = tmp_path / name
            with pytest.raises(ArgumentError) as err:
                if writer == "bytes":
                    atomic_write_bytes(p, b"x", "--json")
                elif writer == "json":
                    write_json(p, {"a": 1})
                elif writer == "tree":
                    atomic_write_tree({tmp_path / "ok.txt": "fine", p: "x"}, "--out")
                else:
                    check_writable(p, "--json")
            msg = str(err.value)
            assert msg.startswith(("--json: ", "--out: ")) and "\n" not in msg, msg
            assert str(p) in msg and "left alone" in msg, msg
        assert _tree_state(tmp_path) == before          # nothing replaced, nothing added
    finally:
        sock.close()


@pytest.mark.skipif(not os.path.exists("/dev/full") or os.geteuid() != 0, reason="needs root and /dev/full")
def test_device_node_is_not_replaced():
    st = os.lstat("/dev/full")
    with pytest.raises(ArgumentError, match="character device"):
        write_json("/dev/full", {"a": 1})
    after = os.lstat("/dev/full")
    assert _stat.S_ISCHR(after.st_mode) and after.st_rdev == st.st_rdev


def test_json_over_dev_stdout_symlink_is_refused(tmp_path):
    if not os.path.islink("/dev/stdout"):
        pytest.skip("/dev/stdout is not a symlink here")
    with pytest.raises(ArgumentError, match="symbolic link"):
        write_json("/dev/stdout", {"a": 1})
    assert os.path.islink("/dev/stdout")


# --------------------------------------------------------------------------- defect 28
def test_output_paths_empty_same_and_special(tmp_path):
    p, j = tmp_path / "a.png", tmp_path / "a.json"
    check_output_paths(str(p), str(j))                                  # fine
    check_output_paths(None, None)
    for plot, js, arg, words in [("", str(j), "--plot", "empty file name"),
                                 (str(p), "  ", "--json", "empty file name"),
                                 (str(p), str(p), "--json", "same file as --plot"),
                                 (str(p), str(tmp_path / "." / "a.png"), "--json", "same file as --plot"),
                                 (str(tmp_path / "d") + os.sep, None, "--plot", "names a directory")]:
        with pytest.raises(ArgumentError) as err:
            check_output_paths(plot, js)
        assert str(err.value).startswith(arg + ": ") and words in str(err.value), err.value
    (tmp_path / "real.json").write_text("x")
    (tmp_path / "alias.png").symlink_to(tmp_path / "real.json")
    with pytest.raises(ArgumentError, match="same file|symbolic link"):
        check_output_paths(str(tmp_path / "alias.png"), str(tmp_path / "real.json"))
    with pytest.raises(ArgumentError, match="^--out: empty"):
        check_output_paths({"--plot": str(p), "--out": ""})
    assert sorted(q.name for q in tmp_path.iterdir()) == ["alias.png", "real.json"]   # nothing written


# --------------------------------------------------------------------------- defect 10
def _old_new(root, n=4):
    files_old = {root / "m" / f"f{i}.py": f"old {i}\n" for i in range(n)}
    files_old[root / "m" / "c" / "deep.h"] = "old deep\n"
    files_old[root / "gone.txt"] = "to be removed\n"
    for p, t in files_old.items():
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(t)
    new = {p: t.replace("old", "new") for p, t in files_old.items() if p.name != "gone.txt"}
    new[root / "m" / "added.py"] = "new added\n"
    return files_old, new


def _contents(root):
    return {str(p.relative_to(root)): p.read_text() for p in sorted(root.rglob("*")) if p.is_file()}


def _killed_write(root, new, fn_name, k):
    """Fork; in the child, SIGKILL the process at the k-th call of os.<fn_name> inside the write."""
    pid = os.fork()
    if pid == 0:                                       # child
        try:
            real = getattr(os, fn_name)
            calls = [0]

            def dying(*a, **kw):
                calls[0] += 1
                if calls[0] == k:
                    os.kill(os.getpid(), signal.SIGKILL)
                return real(*a, **kw)
            setattr(os, fn_name, dying)
            atomic_write_tree(new, "--out", root=root, remove=[root / "gone.txt"])
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    return os.WIFSIGNALED(status)


def test_killed_tree_write_is_rolled_back_or_completed(tmp_path):
    """A kill at every rename and every fsync of the write: after recovery the tree is all old
    or all new, and no temporary or journal is left (it was 14 of 58 replaced, 44 .tmp left)."""
    outcomes = {"old": 0, "new": 0}
    for fn_name, calls in (("fsync", 16), ("replace", 10)):
        for k in range(1, calls + 1):
            root = tmp_path / f"{fn_name}{k}"
            old, new = _old_new(root)
            old_c = _contents(root)
            killed = _killed_write(root, new, fn_name, k)
            if not killed:
                assert _contents(root) != old_c
                continue
            report = recover_tree(root)
            after = _contents(root)
            assert not stray_temporaries(root), (fn_name, k)
            assert not (root / JOURNAL).exists()
            assert not [p for p in root.rglob("*") if p.name.endswith(".tmp")]
            expected_new = {str(p.relative_to(root)): t for p, t in new.items()}
            assert after in (old_c, expected_new), (fn_name, k, after)
            state = "old" if after == old_c else "new"
            outcomes[state] += 1
            if state == "new" and report["completed"]:
                assert set(report["completed"]) <= set(expected_new) | {"gone.txt"}
    assert outcomes["old"] >= 3 and outcomes["new"] >= 3, outcomes   # both sides of the commit hit


def test_recover_removes_stray_temporaries_only(tmp_path):
    (tmp_path / "keep.py").write_text("x")
    (tmp_path / "notes.tmp").write_text("a user's file, not an nhgen temporary")
    (tmp_path / "sub").mkdir()
    stray = [tmp_path / ".keep.py.ab12cd34.tmp", tmp_path / "sub" / ".f.h.zz_9xq01.tmp"]
    for s in stray:
        s.write_text("junk")
    assert stray_temporaries(tmp_path) == sorted(stray)
    report = recover_tree(tmp_path)
    assert sorted(report["removed_temporaries"]) == sorted(str(s.relative_to(tmp_path)) for s in stray)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["keep.py", "notes.tmp", "sub"]


def test_tree_write_leaves_no_journal_and_replaces_only_regular_files(tmp_path):
    old, new = _old_new(tmp_path)
    atomic_write_tree(new, "--out", remove=[tmp_path / "gone.txt"])
    assert _contents(tmp_path) == {str(p.relative_to(tmp_path)): t for p, t in new.items()}
    assert not (tmp_path / JOURNAL).exists() and not stray_temporaries(tmp_path)
    mode = os.stat(tmp_path / "m" / "added.py").st_mode & 0o777
    assert mode == fileio._MODE


def test_unreadable_journal_is_rolled_back(tmp_path):
    (tmp_path / "a.txt").write_text("old")
    (tmp_path / ".a.txt.0123abcd.tmp").write_text("staged")
    (tmp_path / JOURNAL).write_text('{"version": 1, "state": "commit", "writes": [["../x", "a.txt"]]}')
    recover_tree(tmp_path)                                     # a path outside the tree: not trusted
    assert _contents(tmp_path) == {"a.txt": "old"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


@pytest.mark.parametrize("opts,arg,words", [
    (["--json", "{link}"], "--json", "is a symbolic link"),
    (["--json", "{fifo}"], "--json", "is a FIFO"),
    (["--json="], "--json", "empty file name"),
    (["--plot="], "--plot", "empty file name"),
    (["--plot", "{d}/same.png", "--json", "{d}/same.png"], "--json", "same file as --plot"),
])
def test_simulate_refuses_bad_outputs_before_running(tmp_path, capsys, opts, arg, words):
    target = tmp_path / "target.json"
    target.write_text("keep")
    (tmp_path / "link.json").symlink_to(target)
    os.mkfifo(tmp_path / "fifo.json")
    before = _tree_state(tmp_path)
    fmt = {"link": tmp_path / "link.json", "fifo": tmp_path / "fifo.json", "d": tmp_path}
    rc = main(["simulate", "robot-coordinate", *[o.format(**fmt) for o in opts]])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith(f"nhgen: error: {arg}: ") and words in err, err
    assert _tree_state(tmp_path) == before


def test_concurrent_tree_writes_queue_on_the_lock(tmp_path):
    """Three writers of the same tree at once: the result is one writer's tree, whole."""
    import threading
    names = [f"d{i % 2}/f{i}.txt" for i in range(6)]
    errors = []

    def writer(tag):
        try:
            for _ in range(2):
                atomic_write_tree({tmp_path / n: f"{tag} {n}\n" for n in names}, "--out", root=tmp_path)
        except BaseException as exc:   # noqa: BLE001 - reported below
            errors.append(exc)
    threads = [threading.Thread(target=writer, args=(f"w{k}",)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    contents = _contents(tmp_path)
    tags = {text.split()[0] for text in contents.values()}
    assert sorted(contents) == sorted(names) and len(tags) == 1, contents
    assert not stray_temporaries(tmp_path)
