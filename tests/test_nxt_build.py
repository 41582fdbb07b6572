"""The generated app as nxtOSEK builds it, checked without an nxtOSEK tree: the Makefile's
rules against a stand-in of ecrobot.mak's structure, the file dates that keep sg.exe (wine)
from running, the stub headers against the real declarations, the stack proof per task and
what `nhgen deploy nxt` says about the build."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from conftest import require_tool
from nhgen.cli import main
from nhgen.nxt.app import STUB_INCLUDE, load_app, render_app
from nhgen.nxt.deploy import KERNEL_FILES, deploy_nxt

FIX = Path(__file__).parent / "fixtures"
FIX_GEN = FIX / "nxt_generated"
FIX_APPS = FIX / "nxt_apps"

#: The rules of nxtOSEK's ecrobot/ecrobot.mak (daniel-contrib/nxtOSEK) that the generated
#: Makefile meets, reduced to their structure: a first rule that only prints the settings
#: ("PHONY: EnvironmentMessage", the missing dot), objects under $(O_PATH), and the kernel
#: files made from the OIL file by "$(WINECMD) sg.exe".
STAND_IN_ECROBOT_MAK = """\
PHONY: EnvironmentMessage
EnvironmentMessage:
\t@echo " CC      arm-none-eabi-gcc"
ifndef WINECMD
WINECMD := /usr/local/bin/wine-headless
endif
C_OBJECTS = $(addprefix $(O_PATH)/,$(TARGET_SOURCES:.c=.o) kernel_cfg.o)
.PHONY: all
all: toppers_cfg $(TARGET).rxe
toppers_cfg:
$(TARGET).rxe: $(C_OBJECTS)
\t@echo linked > $@
$(O_PATH)/%.o: %.c kernel_id.h
\t@mkdir -p $(dir $@) && echo obj > $@
kernel_cfg.c kernel_id.h implementation.oil : $(TOPPERS_OSEK_OIL_SOURCE)
\t$(WINECMD) $(TOPPERS_OSEK_ROOT_SG)/sg/sg.exe $(TOPPERS_OSEK_OIL_SOURCE)
"""


@pytest.fixture
def stand_in_tree(tmp_path):
    root = tmp_path / "nxtOSEK"
    (root / "ecrobot").mkdir(parents=True)
    (root / "toppers_osek" / "kernel").mkdir(parents=True)
    (root / "ecrobot" / "ecrobot.mak").write_text(STAND_IN_ECROBOT_MAK)
    (root / "ecrobot" / "tool_gcc.mak").write_text("")
    return root


def _make(d: Path, tree: Path, *goals):
    if shutil.which("make") is None:
        pytest.fail("make is needed to check the generated Makefile")
    return subprocess.run(["make", "-C", str(d), *goals, f"NXTOSEK={tree}"], capture_output=True, text=True)


def _dry_app(tmp_path, monkeypatch) -> Path:
    monkeypatch.delenv("NXTOSEK", raising=False)
    out = tmp_path / "robot"
    deploy_nxt(str(FIX_APPS / "robot.toml"), out, dry_run=True, generated=FIX_GEN, check_timing=False)
    return out


def test_files_are_dated_so_the_kernel_files_are_newer_than_the_oil(tmp_path, monkeypatch):
    out = _dry_app(tmp_path, monkeypatch)
    oil = (out / "robot.oil").stat().st_mtime
    for n in KERNEL_FILES:
        assert (out / n).stat().st_mtime > oil, n
    # written in name order, implementation.oil < kernel_cfg.c < robot.oil: the old defect
    assert sorted(["robot.oil", *KERNEL_FILES])[-1] == "robot.oil"


def test_bare_make_builds_without_sg_or_wine_into_o_path(tmp_path, monkeypatch, stand_in_tree):
    out = _dry_app(tmp_path, monkeypatch)
    mk = (out / "Makefile").read_text()
    assert re.search(r"^O_PATH \?= build$", mk, re.M) and ".DEFAULT_GOAL := all" in mk
    res = _make(out, stand_in_tree)                       # a bare `make`, as generated
    assert res.returncode == 0, res.stderr
    assert (out / "robot.rxe").read_text() == "linked\n"
    assert (out / "build" / "kernel_cfg.o").is_file() and (out / "build" / "nh_app.o").is_file()
    assert "sg.exe" not in res.stdout + res.stderr and "wine" not in res.stdout + res.stderr
    for n in KERNEL_FILES:
        assert (out / n).is_file()                         # nothing deleted by a bare make


@pytest.mark.parametrize("damage", ["touch-oil", "delete-kernel-file"])
def test_stale_or_missing_kernel_file_gets_a_clear_message(tmp_path, monkeypatch, stand_in_tree, damage):
    out = _dry_app(tmp_path, monkeypatch)
    if damage == "touch-oil":
        os.utime(out / "robot.oil")
    else:
        (out / "kernel_cfg.c").unlink()
    res = _make(out, stand_in_tree, "all")
    assert res.returncode != 0
    assert "kernel_cfg.c, kernel_id.h or implementation.oil is missing or older than robot.oil" in res.stderr
    assert "nhgen deploy nxt" in res.stderr and "wine-headless" not in res.stderr


def test_makefile_names_a_tree_that_is_not_nxtosek(tmp_path, monkeypatch):
    out = _dry_app(tmp_path, monkeypatch)
    res = _make(out, tmp_path / "nowhere", "all")
    assert res.returncode != 0 and "is not an nxtOSEK tree (no ecrobot/ecrobot.mak)" in res.stderr


def test_start_option_sets_nxtosek_switch(tmp_path, monkeypatch):
    monkeypatch.delenv("NXTOSEK", raising=False)
    a = load_app(str(FIX_APPS / "robot.toml"), generated=FIX_GEN)
    assert a.start == "run-button" and "NO_RUN_ENTER_STOP_EXIT" not in render_app(a, FIX_GEN)["Makefile"]
    b = load_app(str(FIX_APPS / "robot.toml"), generated=FIX_GEN, start="auto")
    assert "USER_DEF += NO_RUN_ENTER_STOP_EXIT" in render_app(b, FIX_GEN)["Makefile"]


# ------------------------------------------------------------------ what deploy says about the build
def _no_measurements(monkeypatch):
    """The build messages do not need the timing and the stack proof (tested elsewhere)."""
    import nhgen.nxt.deploy as dep
    monkeypatch.setattr(dep, "measure_timing", lambda app, files: None)
    monkeypatch.setattr(dep, "prove_stacks", lambda app, files: ([], "not measured in this test"))


def test_deploy_says_no_build_ran_and_why(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("NXTOSEK", raising=False)
    _no_measurements(monkeypatch)
    base = ["deploy", "nxt", "--app", str(FIX_APPS / "robot.toml"), "--generated", str(FIX_GEN)]
    assert main(base + ["--out", str(tmp_path / "a")]) == 0
    assert "build: not run: NXTOSEK is not set" in capsys.readouterr().out
    assert main(base + ["--out", str(tmp_path / "b"), "--dry-run"]) == 0
    assert "build: not run (--dry-run)" in capsys.readouterr().out


@pytest.mark.parametrize("rel, missing", [(None, "ecrobot/ecrobot.mak"), ("ecrobot/ecrobot.mak", "ecrobot/tool_gcc.mak")])
def test_deploy_names_what_the_nxtosek_tree_lacks(tmp_path, capsys, rel, missing):
    tree = tmp_path / "tree"
    tree.mkdir()
    if rel:
        (tree / rel).parent.mkdir(parents=True)
        (tree / rel).write_text("")
    out = tmp_path / "o"
    code = main(["deploy", "nxt", "--app", str(FIX_APPS / "robot.toml"), "--generated", str(FIX_GEN), "--out", str(out),
                 "--nxtosek", str(tree)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and f"(no {missing})" in err and "--nxtosek" in err and "\n" not in err
    assert not out.exists()


@pytest.mark.arm
def test_failed_make_keeps_the_previous_build(tmp_path, monkeypatch, capsys, stand_in_tree):
    """A make that fails shows its first error line and leaves the output folder as it was."""
    require_tool("arm-none-eabi-gcc")
    out = _dry_app(tmp_path, monkeypatch)
    _no_measurements(monkeypatch)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    mak = stand_in_tree / "ecrobot" / "ecrobot.mak"
    mak.write_text(mak.read_text().replace("\t@echo linked > $@", "\t@echo 'robot.c:1:1: error: boom' >&2; false"))
    code = main(["deploy", "nxt", "--app", str(FIX_APPS / "robot.toml"), "--generated", str(FIX_GEN), "--out", str(out),
                 "--nxtosek", str(stand_in_tree)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "make all failed: robot.c:1:1: error: boom" in err and "previous build" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if "nhgen-build" in p.name]


# ------------------------------------------------------------------ stub headers = the real ones
#: Declarations of the real headers that the generated code uses, from daniel-contrib/nxtOSEK
#: (nxtOSEK 3.02): lejos_nxj/src/nxtvm/platform/nxt/mytypes.h (U8..S32), ecrobot/c/ecrobot_types.h
#: (CHAR, UINT, SINT, F32, F64), ecrobot/c/ecrobot_interface.h (MOTOR_PORT_T, SYSTEM_T, the motor
#: API), ecrobot/c/ecrobot_bluetooth.h, lejos .../systick.h, toppers_osek/include/osek.h (BOOL,
#: UINT8.., StatusType, E_OK; _int32_ is long in config/at91sam7s-gnu/tool_defs.h),
#: toppers_osek/include/kernel.h (TaskType.., AppModeType), toppers_osek/kernel/osek_kernel.h
#: (Priority, IPL, VP, FP, TPRI_MINTASK).
REAL_TYPES = {
    "U8": "unsigned char", "S8": "signed char", "U16": "unsigned short", "S16": "signed short",
    "U32": "unsigned long", "S32": "signed long", "CHAR": "char", "UINT": "unsigned int", "SINT": "signed int",
    "F32": "float", "F64": "double",
    "UINT8": "unsigned char", "UINT16": "unsigned short", "UINT32": "unsigned long", "BOOL": "int",
    "StatusType": "unsigned char", "TaskType": "unsigned char", "TaskStateType": "unsigned char",
    "ResourceType": "unsigned char", "EventMaskType": "unsigned long", "TickType": "unsigned long",
    "AlarmType": "unsigned char", "AppModeType": "unsigned char", "OSServiceIdType": "unsigned char",
    "IsrType": "unsigned char", "CounterType": "unsigned char", "Priority": "unsigned char",
    "IPL": "unsigned char", "VP": "void *", "FP": "void (*)(void)",
}
REAL_VALUES = {
    "NXT_PORT_A": 0, "NXT_PORT_B": 1, "NXT_PORT_C": 2,
    "EXECUTED_FROM_FLASH": 0, "EXECUTED_FROM_SRAM": 1, "DEVICE_NO_INIT": 2, "DEVICE_INITIALIZED": 3,
    "BT_NO_INIT": 4, "BT_INITIALIZED": 5, "BT_CONNECTED": 6, "BT_STREAM": 7,
    "BT_MAX_RX_BUF_SIZE": 128, "E_OK": 0, "TPRI_MINTASK": 0, "TNUM_PRIORITY": 16,
}
REAL_PROTOTYPES = {
    "ecrobot_get_motor_rev": "S32 ecrobot_get_motor_rev(U8 port_id)",
    "ecrobot_set_motor_speed": "void ecrobot_set_motor_speed(U8 port_id, S8 speed)",
    "ecrobot_init_bt_slave": "void ecrobot_init_bt_slave(const CHAR* pin)",
    "ecrobot_term_bt_connection": "void ecrobot_term_bt_connection(void)",
    "ecrobot_get_bt_status": "SINT ecrobot_get_bt_status(void)",
    "ecrobot_send_bt_packet": "U32 ecrobot_send_bt_packet(U8* buf, U32 bufLen)",
    "ecrobot_read_bt_packet": "U32 ecrobot_read_bt_packet(U8* buf, U32 bufLen)",
    "ecrobot_send_bt": "U32 ecrobot_send_bt(const void* buf, U32 off, U32 len)",
    "ecrobot_read_bt": "U32 ecrobot_read_bt(void* buf, U32 off, U32 len)",
    "systick_get_ms": "U32 systick_get_ms(void)",
    "systick_wait_ms": "void systick_wait_ms(U32 ms)",
    "ActivateTask": "StatusType ActivateTask(TaskType tskid)",
    "TerminateTask": "StatusType TerminateTask(void)",
    "ChainTask": "StatusType ChainTask(TaskType tskid)",
    "Schedule": "StatusType Schedule(void)",
    "GetResource": "StatusType GetResource(ResourceType resid)",
    "ReleaseResource": "StatusType ReleaseResource(ResourceType resid)",
    "SignalCounter": "StatusType SignalCounter(CounterType cntid)",
    "StartOS": "void StartOS(AppModeType mode)",
    "ShutdownOS": "void ShutdownOS(StatusType ercd)",
    "object_initialize": "void object_initialize(void)",      # kernel/osek_kernel.h
}


def _stub_names() -> set[str]:
    text = "\n".join(p.read_text() for p in (STUB_INCLUDE / "ecrobot_interface.h", STUB_INCLUDE / "kernel.h",
                                              STUB_INCLUDE / "osek_kernel.h"))
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    names = set(re.findall(r"typedef\s+[^;{]*?\b(\w+)\s*;", text))
    names |= set(re.findall(r"typedef\s+void\s*\(\s*\*\s*(\w+)\s*\)", text))
    names |= set(re.findall(r"extern\s+[\w\s\*]+?\b(\w+)\s*\(", text))
    for body in re.findall(r"typedef\s+enum\s*\{([^}]*)\}", text):
        names |= set(re.findall(r"\b([A-Z_][A-Z0-9_]+)\b", body))
    names |= set(re.findall(r"#define\s+([A-Z][A-Z0-9_]+)\b(?!\()", text))
    return names - {"NH_STUB_ECROBOT_INTERFACE_H", "NH_STUB_KERNEL_H", "NH_STUB_OSEK_KERNEL_H", "NULL",
                    "TPRI_MAXTASK"}


def test_stub_headers_declare_only_what_the_real_headers_have():
    names = _stub_names()
    known = set(REAL_TYPES) | set(REAL_VALUES) | set(REAL_PROTOTYPES) | {"SYSTEM_T", "MOTOR_PORT_T"}
    assert names - known == set(), "stub declarations the real headers lack or the table misses"
    assert "ecrobot_set_motor_rev" not in names


def test_stub_headers_match_the_real_declarations(tmp_path):
    """Every type, value and prototype of the table, checked by the compiler against the stubs:
    a type that differs fails __builtin_types_compatible_p, a prototype that differs is a
    conflicting redeclaration."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.fail("no host C compiler")
    lines = ['#include "kernel.h"', '#include "osek_kernel.h"', '#include "ecrobot_interface.h"']
    for name, real in REAL_TYPES.items():
        lines.append(f'_Static_assert(__builtin_types_compatible_p({name}, {real}), "{name} is {real}");')
    for name, v in REAL_VALUES.items():
        lines.append(f'_Static_assert(({name}) == {v}, "{name} == {v}");')
    for proto in REAL_PROTOTYPES.values():
        lines.append(f"extern {proto};")
    c = tmp_path / "check.c"
    c.write_text("\n".join(lines) + "\n")
    res = subprocess.run([cc, "-std=gnu99", "-Wall", "-Werror", "-fsyntax-only", "-I", str(STUB_INCLUDE), str(c)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    # and the check can fail: a wrong table entry is caught
    c.write_text(c.read_text().replace('_Static_assert((BT_STREAM) == 7', '_Static_assert((BT_STREAM) == 3'))
    assert subprocess.run([cc, "-std=gnu99", "-fsyntax-only", "-I", str(STUB_INCLUDE), str(c)],
                          capture_output=True).returncode != 0


# ------------------------------------------------------------------ stack proof
def test_stack_callgraph_parsing_and_refusals():
    from nhgen.nxt import stack as S
    ci = ('graph: { title: "a.c"\n'
          'node: { title: "TaskMainX" label: "TaskMainX\\na.c:1:1\\n8 bytes (static)" }\n'
          'node: { title: "a.c:helper" label: "helper\\na.c:2:1\\n40 bytes (static)" }\n'
          'node: { title: "ecrobot_send_bt" label: "ecrobot_send_bt\\nx.h:3:1" shape : ellipse }\n'
          'edge: { sourcename: "TaskMainX" targetname: "a.c:helper" label: "a.c:1:5" }\n'
          'edge: { sourcename: "a.c:helper" targetname: "ecrobot_send_bt" label: "a.c:2:5" }\n}\n')
    g = S.parse_callgraph(ci)
    assert g[0]["a.c:helper"] == ("helper", 40, "static")
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "a.ci"
        p.write_text(ci)
        graph = S.load_callgraphs([p])
        depth, path = S.worst_path("TaskMainX", graph, {})
        assert depth == 8 + 40 + S.NXTOSEK_STACK["ecrobot_send_bt"]
        assert path[0] == "TaskMainX 8"
        p.write_text(ci.replace("ecrobot_send_bt", "mystery_call"))
        with pytest.raises(S.StackProofError, match="mystery_call"):
            S.worst_path("TaskMainX", S.load_callgraphs([p]), {})
        rec = ci.replace('targetname: "ecrobot_send_bt"', 'targetname: "TaskMainX"')
        p.write_text(rec)
        with pytest.raises(S.StackProofError, match="recursion"):
            S.worst_path("TaskMainX", S.load_callgraphs([p]), {})
        p.write_text(ci.replace("40 bytes (static)", "40 bytes (dynamic)"))
        with pytest.raises(S.StackProofError, match="dynamic"):
            S.worst_path("TaskMainX", S.load_callgraphs([p]), {})


@pytest.fixture(scope="module")
def compiled_apps(tmp_path_factory):
    require_tool("arm-none-eabi-gcc")
    require_tool("arm-none-eabi-objdump")
    from nhgen.nxt.build import cross_compile
    out = {}
    for name in ("robot", "usv"):
        a = load_app(name)
        d = tmp_path_factory.mktemp(name)
        (d / "app").mkdir()
        for n, t in render_app(a).items():
            (d / "app" / n).write_text(t)
        out[name] = (a, d / "app", cross_compile(d / "app", d / "obj"))
    return out


@pytest.mark.arm
@pytest.mark.parametrize("name", ["robot", "usv"])
def test_every_task_stack_is_proven_with_margin(compiled_apps, name):
    from nhgen.nxt import stack as S
    app, _, rep = compiled_apps[name]
    res = {s.task: s for s in S.prove_stacks(app, rep.callgraphs, rep.elf)}
    assert set(res) == {"Control", "Comm", "Background"}
    assert res["Background"].stack == 512
    for s in res.values():
        assert s.margin >= S.MIN_MARGIN and s.worst == s.own + S.ISR_FRAME
        assert s.path.startswith(f"TaskMain{s.task} ")
        print(f"\n{name} {s.task}: {s.worst} B of {s.stack} B ({s.path})")
    # the Background path is the ECRobot slave init (measured from the real sources)
    assert "ecrobot_init_bt_slave" in res["Background"].path
    assert res["Background"].own >= S.NXTOSEK_STACK["ecrobot_init_bt_slave"]


@pytest.mark.arm
def test_static_stack_bound_covers_the_emulated_control_step(compiled_apps, tmp_path):
    """The proven bound of the control task is at least the deepest stack the emulated control
    step touched (Unicorn, every mode)."""
    require_tool("py:unicorn")
    from nhgen.nxt import build, cycles, stack as S
    for name in ("robot", "usv"):
        app, d, rep = compiled_apps[name]
        res = {s.task: s for s in S.prove_stacks(app, rep.callgraphs, rep.elf)}
        elf = build.build_replay_arm(d, tmp_path / f"{name}.elf")
        measured = max(c.stack_max for c in cycles.count_control_step(elf, app.manifest(), steps=3))
        assert 0 < measured <= res["Control"].own, (name, measured, res["Control"].own)


@pytest.mark.arm
def test_a_stack_without_margin_fails_the_deploy(tmp_path, capsys, monkeypatch):
    """The 256 B Background stack of the old apps: its worst case (ECRobot's slave init and the
    interrupt frames) leaves less than 25 %."""
    require_tool("arm-none-eabi-gcc")
    import nhgen.nxt.deploy as dep
    monkeypatch.setattr(dep, "measure_timing", lambda app, files: None)   # the proof alone
    src = (FIX_APPS / "robot.toml").read_text().replace("background = 512", "background = 256")
    p = tmp_path / "robot.toml"
    p.write_text(src)
    code = main(["deploy", "nxt", "--app", str(p), "--generated", str(FIX_GEN), "--out", str(tmp_path / "o"),
                 "--dry-run"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "task Background" in err and "below the 25% margin" in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_nxt_crc_equals_the_host_crc(tmp_path):
    """The NXT's nibble-table CRC-16/CCITT-FALSE (nh_proto.c), built for the host, against the
    host's bitwise one (nhgen.nxt.protocol.crc16) and the standard check value."""
    import random
    from nhgen.nxt import protocol as P
    from nhgen.nxt.app import NXT_TEMPLATES
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.fail("no host C compiler")
    rng = random.Random(7)
    cases = [b"123456789", b"", b"\x00", b"\xff" * 126] + [bytes(rng.randrange(256) for _ in range(rng.randrange(130)))
                                                          for _ in range(200)]
    main_c = tmp_path / "crc.c"
    main_c.write_text('#include <stdio.h>\n#include "nh_proto.h"\nint main(void) { static unsigned char b[256]; '
                      'unsigned int n, i, v; while (scanf("%u", &n) == 1) { for (i = 0; i < n; i++) { '
                      'scanf("%u", &v); b[i] = (unsigned char)v; } printf("%u\\n", nh_crc16(b, n)); } return 0; }\n')
    exe = tmp_path / "crc"
    subprocess.run([cc, "-std=gnu99", "-O2", "-Wall", "-Werror", "-I", str(NXT_TEMPLATES), str(main_c),
                    str(NXT_TEMPLATES / "nh_proto.c"), "-o", str(exe)], check=True)
    stdin = "".join(f"{len(c)} " + " ".join(map(str, c)) + "\n" for c in cases)
    got = [int(x) for x in subprocess.run([str(exe)], input=stdin, capture_output=True, text=True, check=True).stdout.split()]
    assert got == [P.crc16(c) for c in cases]
    assert got[0] == 0x29B1


def test_a_toolchain_too_old_for_the_flags_is_named(tmp_path, monkeypatch, capsys, stand_in_tree):
    """An arm-none-eabi-gcc that rejects -fcallgraph-info (gcc 9 and older) stops the deploy
    before anything is written."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    fake = bindir / "arm-none-eabi-gcc"
    fake.write_text("#!/bin/sh\nif [ \"$1\" = -dumpversion ]; then echo 9.2.1; exit 0; fi\n"
                    "echo \"arm-none-eabi-gcc: error: unrecognized command-line option '-fcallgraph-info=su'\" >&2\n"
                    "exit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bindir}{os.pathsep}{os.environ['PATH']}")
    out = tmp_path / "o"
    code = main(["deploy", "nxt", "--app", str(FIX_APPS / "robot.toml"), "--generated", str(FIX_GEN), "--out", str(out),
                 "--nxtosek", str(stand_in_tree)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "arm-none-eabi-gcc 9.2.1 is too old" in err and "-fcallgraph-info" in err and "\n" not in err
    assert not out.exists()


def test_upload_without_a_brick_is_a_clear_message(tmp_path, monkeypatch):
    import sys
    import types
    from nhgen.errors import NhgenError
    from nhgen.nxt.deploy import upload_rxe

    class BrickNotFoundError(Exception):
        pass

    def find():
        raise BrickNotFoundError()

    locator = types.SimpleNamespace(find=find, BrickNotFoundError=BrickNotFoundError)
    monkeypatch.setitem(sys.modules, "nxt", types.SimpleNamespace(locator=locator))
    monkeypatch.setitem(sys.modules, "nxt.locator", locator)
    rxe = tmp_path / "robot.rxe"
    rxe.write_bytes(b"\0" * 16)
    with pytest.raises(NhgenError, match="no NXT brick found over USB or Bluetooth"):
        upload_rxe(rxe)


def _nh_math_names(app_dir: Path) -> set[str]:
    """The out-of-line functions and the tables that nh_math.h defines ``static`` in every unit."""
    text = (app_dir / "nh_math.h").read_text()
    funcs = set(re.findall(r"^NH_OUTLINE\s+[\w\s\*]*?\b(nh_\w+)\s*\(", text, re.M))
    tables = set(re.findall(r"^static\s+const\s+\w+\s+(NH_\w+)\s*\[", text, re.M))
    assert {"nh_sincosf", "nh_powf", "nh_spowf"} <= funcs and {"NH_POW_INVC"} <= tables
    return funcs | tables


def _symbol_copies(path: Path, names: set[str]) -> dict[str, int]:
    """How many function or data symbols of each name in ``names`` the ELF holds (pyelftools)."""
    from elftools.elf.elffile import ELFFile
    counts: dict[str, int] = {}
    with open(path, "rb") as fh:
        for sym in ELFFile(fh).get_section_by_name(".symtab").iter_symbols():
            if sym.name in names and sym["st_info"]["type"] in ("STT_FUNC", "STT_OBJECT"):
                counts[sym.name] = counts.get(sym.name, 0) + 1
    return counts


@pytest.mark.arm
@pytest.mark.parametrize("name", ["robot", "usv"])
def test_the_app_links_one_copy_of_each_math_function(compiled_apps, name):
    """The bundle sources are compiled as one unit (nh_laws.c), so nh_math.h's static functions
    and pow/sincos tables are linked once; the Makefile never names a bundle source itself."""
    require_tool("py:elftools")
    app, d, rep = compiled_apps[name]
    names = _nh_math_names(d)
    counts = _symbol_copies(rep.elf, names)
    assert counts and max(counts.values()) == 1, {n: c for n, c in counts.items() if c > 1}
    assert counts.get("nh_sincosf") == 1 and counts.get("nh_sincosf_fixed") == 1
    if name == "usv":
        assert {"nh_powf", "nh_spowf", "nh_powf_fixed", "NH_POW_INVC", "NH_POW_LOGC", "NH_POW_EXP2T"} <= set(counts)
    srcs = re.search(r"^TARGET_SOURCES\s*=(.*)$", (d / "Makefile").read_text(), re.M).group(1).split()
    assert "nh_laws.c" in srcs and not set(srcs) & set(app.bundle_sources)
    assert [o for o in rep.objects] == [*srcs, "kernel_cfg.c"]


@pytest.mark.arm
def test_the_copy_count_sees_bundles_compiled_one_by_one(compiled_apps, tmp_path):
    """The counter of the test above finds the two copies that compiling setpoint_smc.c and
    tracking_smc.c as separate units links (the layout before nh_laws.c)."""
    require_tool("py:elftools")
    from nhgen.nxt.build import NXTOSEK_FLAGS, NXTOSEK_INLINE_FLAGS
    _, d, _ = compiled_apps["usv"]
    objs = []
    for b in ("setpoint_smc", "tracking_smc"):
        o = tmp_path / f"{b}.o"
        subprocess.run(["arm-none-eabi-gcc", *NXTOSEK_FLAGS, *NXTOSEK_INLINE_FLAGS, "-I", str(d), "-I", str(STUB_INCLUDE),
                        "-c", str(d / f"{b}.c"), "-o", str(o)], check=True)
        objs.append(str(o))
    merged = tmp_path / "merged.o"
    subprocess.run(["arm-none-eabi-gcc", "-r", "-nostdlib", *objs, "-o", str(merged)], check=True)
    counts = _symbol_copies(merged, _nh_math_names(d))
    assert counts.get("nh_powf") == 2 and counts.get("nh_sincosf") == 2 and counts.get("NH_POW_INVC") == 2
