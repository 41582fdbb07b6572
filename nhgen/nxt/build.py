"""Checking an nxtOSEK app without a brick.

* :func:`cross_compile` compiles every C file the app's Makefile compiles with nxtOSEK's flags
  (plus -Wextra -Wcast-align=strict -Wdouble-promotion -Werror) against the
  project's declarations-only ECRobot/OSEK headers (templates/nxt/stub), links
  the app's own code with stub definitions to measure its footprint, and checks
  the ELF is ARMv4T.
* :func:`build_host` compiles the same app logic for the host with a stub
  ECRobot layer: ``sim`` (real-time, over a pty, with a simulated plant) or
  ``replay`` (recorded inputs on stdin, outputs on stdout).
* :func:`build_replay_arm` cross-compiles the replay harness for qemu-arm
  (newlib semihosting, ``--specs=rdimon.specs``).
"""
from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from ..toolchain import ToolError, elf, gcc
from ..toolchain.gcc import NXTOSEK_FLAGS, NXTOSEK_INLINE_FLAGS, STRICT_FLAGS
from .app import HOST_DIR, STUB_INCLUDE

__all__ = ["NXTOSEK_FLAGS", "NXTOSEK_INLINE_FLAGS", "STRICT_FLAGS", "ToolError", "CrossReport", "cross_compile",
           "build_host", "build_replay_arm", "RXE_LIMIT"]

RXE_LIMIT = 64 * 1024


def _run(cmd: list[str], what: str, cwd: Path | None = None) -> str:
    res = gcc.run(cmd, what, cwd=cwd)
    return res.stdout + res.stderr


@dataclass
class CrossReport:
    objects: dict[str, Path]
    elf: Path
    text: int
    data: int
    bss: int
    cpu_arch: str
    warnings: str
    #: gcc's call graph with frames (-fcallgraph-info=su) of every object, for the stack proof
    callgraphs: list[Path] = field(default_factory=list)

    @property
    def total(self) -> int:
        return self.text + self.data + self.bss

    def as_dict(self) -> dict:
        return {"text": self.text, "data": self.data, "bss": self.bss, "total": self.total,
                "cpu_arch": self.cpu_arch, "limit": RXE_LIMIT}


_STUB_DEFS = r"""
/* definitions for the footprint link only: every ECRobot/OSEK call is a no-op */
#include "kernel.h"
#include "ecrobot_interface.h"
S32 ecrobot_get_motor_rev(U8 p) { (void)p; return 0; }
void ecrobot_set_motor_speed(U8 p, S8 s) { (void)p; (void)s; }
void ecrobot_init_bt_slave(const CHAR *pin) { (void)pin; }
SINT ecrobot_get_bt_status(void) { return BT_STREAM; }
void ecrobot_term_bt_connection(void) { }
U32 ecrobot_send_bt_packet(U8 *b, U32 n) { (void)b; return n; }
U32 ecrobot_read_bt_packet(U8 *b, U32 n) { (void)b; (void)n; return 0; }
U32 ecrobot_send_bt(const void *b, U32 o, U32 n) { (void)b; (void)o; return n; }
U32 ecrobot_read_bt(void *b, U32 o, U32 n) { (void)b; (void)o; (void)n; return 0; }
U32 systick_get_ms(void) { return 0; }
void systick_wait_ms(U32 ms) { (void)ms; }
StatusType ActivateTask(TaskType t) { (void)t; return E_OK; }
StatusType TerminateTask(void) { return E_OK; }
StatusType SignalCounter(CounterType c) { (void)c; return E_OK; }
void alarm_initialize(void) { }
void task_initialize(void) { }
int nh_stub_ctxb[8];
extern void ecrobot_device_initialize(void);
extern void ecrobot_device_terminate(void);
extern void user_1ms_isr_type2(void);
extern void TaskMainControl(void);
extern void TaskMainComm(void);
extern void TaskMainBackground(void);
extern void object_initialize(void);
void nh_footprint_entry(void);
void nh_footprint_entry(void)
{
    ecrobot_device_initialize();
    object_initialize();
    user_1ms_isr_type2();
    TaskMainControl();
    TaskMainComm();
    TaskMainBackground();
    ecrobot_device_terminate();
}
"""


_TARGET_SOURCES = re.compile(r"^TARGET_SOURCES\s*=(.*)$", re.M)


def compiled_sources(app_dir: Path) -> list[Path]:
    """The C files that ``make`` compiles for the app in ``app_dir``: the Makefile's
    ``TARGET_SOURCES`` and ecrobot.mak's ``kernel_cfg.c``.  The bundle sources are among them
    only through the laws unit (nh_laws.c), which includes them."""
    app_dir = Path(app_dir)
    mk = app_dir / "Makefile"
    m = _TARGET_SOURCES.search(mk.read_text()) if mk.is_file() else None
    if not m or not m.group(1).split():
        raise ToolError(f"{mk}: no TARGET_SOURCES line: write the app again with `nhgen deploy nxt`")
    names = m.group(1).split() + ["kernel_cfg.c"]
    missing = [n for n in names if not (app_dir / n).is_file()]
    if missing:
        raise ToolError(f"{app_dir}: {', '.join(missing)} missing: write the app again with `nhgen deploy nxt`")
    return [app_dir / n for n in names]


def cross_compile(app_dir: Path, work: Path | None = None) -> CrossReport:
    """Compile the app in ``app_dir`` for the NXT; raise ToolError on any warning."""
    app_dir = Path(app_dir)
    cc = gcc.arm_cc()
    work = Path(work or tempfile.mkdtemp(prefix="nhgen-nxt-"))
    work.mkdir(parents=True, exist_ok=True)
    objs: dict[str, Path] = {}
    warnings = ""
    for c in compiled_sources(app_dir):
        obj = work / (c.stem + ".o")
        warnings += _run([cc, *NXTOSEK_FLAGS, *NXTOSEK_INLINE_FLAGS, *STRICT_FLAGS, "-fstack-usage", "-fcallgraph-info=su",
                          "-I", str(app_dir), "-I", str(STUB_INCLUDE), "-c", str(c), "-o", str(obj)],
                         f"arm-none-eabi-gcc {c.name}")
        objs[c.name] = obj
    stub = work / "nh_footprint_stub.c"
    stub.write_text(_STUB_DEFS)
    stub_o = work / "nh_footprint_stub.o"
    _run([cc, *NXTOSEK_FLAGS, "-Wno-unused-parameter", "-mfloat-abi=soft", "-I", str(STUB_INCLUDE), "-c", str(stub),
          "-o", str(stub_o)], "footprint stub")
    elf_path = work / "footprint.elf"
    _run([cc, "-mcpu=arm7tdmi", "-mthumb", "-mthumb-interwork", "-mfloat-abi=soft", "-nostartfiles",
          "--specs=nosys.specs", "-Wl,--gc-sections", "-Wl,-e,nh_footprint_entry", "-Wl,-u,nh_footprint_entry",
          f"-Wl,-Map,{work / 'footprint.map'}",
          *map(str, objs.values()), str(stub_o), "-lm", "-lgcc", "-o", str(elf_path)], "footprint link")
    sizes = elf.section_sizes(elf_path)
    text, data, bss = sizes["text"], sizes["data"], sizes["bss"]
    arch = elf.cpu_arch(elf_path)
    cis = [o.with_suffix(".ci") for o in objs.values()]
    missing = [c.name for c in cis if not c.is_file()]
    if missing:
        raise ToolError(f"arm-none-eabi-gcc wrote no call graph ({', '.join(missing)}): -fcallgraph-info needs gcc 10")
    return CrossReport(objects=objs, elf=elf_path, text=text, data=data, bss=bss, cpu_arch=arch, warnings=warnings,
                       callgraphs=cis)


def _logic_sources(app_dir: Path) -> list[Path]:
    """The app's control and protocol logic and the controller, without the OS tasks."""
    return [c for c in compiled_sources(app_dir)
            if not (c.name.endswith("_app.c") and c.name != "nh_app.c") and c.name != "kernel_cfg.c"]


def build_host(app_dir: Path, kind: str, out: Path) -> Path:
    """Build the host ``sim`` or ``replay`` binary of an app with the system cc."""
    cc = gcc.host_cc()
    harness = HOST_DIR / ("ecrobot_sim.c" if kind == "sim" else "replay.c")
    extra = ["-DNH_HOST_SIM"] if kind == "sim" else []
    _run([cc, *gcc.NXT_HOST_FLAGS, *extra, "-I", str(app_dir), "-I", str(HOST_DIR), "-I", str(STUB_INCLUDE),
          *map(str, _logic_sources(app_dir)), str(harness), "-lm", "-o", str(out)], f"host build ({kind})")
    return Path(out)


def build_replay_arm(app_dir: Path, out: Path) -> Path:
    """The replay harness cross-compiled for ARMv4T (qemu-arm -cpu ti925t)."""
    cc = gcc.arm_cc()
    flags = [f for f in NXTOSEK_FLAGS if f != "-ffreestanding"] + [f for f in STRICT_FLAGS]
    _run([cc, *flags, "-I", str(app_dir), "-I", str(HOST_DIR), "-I", str(STUB_INCLUDE),
          *map(str, _logic_sources(app_dir)), str(HOST_DIR / "replay.c"), "--specs=rdimon.specs",
          "-Wl,--gc-sections", "-lm", "-o", str(out)], "ARM replay build")
    return Path(out)

