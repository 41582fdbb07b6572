"""Stack proof per OSEK task of an nxtOSEK app.

Every C file of the app is compiled with ``-fstack-usage -fcallgraph-info=su``: gcc writes
each function's frame (``.su``) and its call graph with the frames (``.ci``, VCG).  A task's
worst case is the deepest path from its entry (``TaskMain<Task>``) through that graph, where

* a callee defined in the app takes its own frame and its own worst path;
* a callee of nxtOSEK (ECRobot, leJOS drivers, the TOPPERS/OSEK kernel) takes its worst path
  measured from the real sources, :data:`NXTOSEK_STACK` below;
* a callee from libgcc or newlib (soft float, ``memcpy``) takes the frame read from its
  prologue in the linked image (``push``/``stmfd``/``sub sp``), and that of its own callees;

plus :data:`ISR_FRAME`, the most the ARM7 port of TOPPERS/OSEK puts on a running task's
stack when it is interrupted and preempted.  Recursion, a dynamic frame or an unknown callee
is refused: the proof must bound everything.  A task whose worst case leaves less than
:data:`MIN_MARGIN` of its ``STACKSIZE`` fails the deploy.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import NhgenError
from ..toolchain import gcc
from ..toolchain.elf import function_symbols

#: required free share of each task's STACKSIZE above its proven worst case
MIN_MARGIN = 0.25

#: The interrupt and preemption frames of the ARM7 port (nxtOSEK 3.02 / daniel-contrib,
#: toppers_osek/config/at91sam7s-gnu): every NXT interrupt enters through
#: ``irq_wrapper_type2`` (irq.s), which pushes r0-r3, r8-r11, ip, lr (40 B) and then the
#: interrupted spsr and lr (8 B) on the system-mode stack, that is the running task's own
#: stack, before ``_interrupt`` (cpu_support.S) moves to the system stack for the handler
#: (nested interrupts land there too).  A preemption on return (``ret_int`` -> ``dispatch``)
#: then pushes r4-r11, lr (36 B) on the preempted task's stack.  48 + 36 = 84 B.
ISR_FRAME = 48 + 36

#: Worst stack depth in bytes of each nxtOSEK function an app calls, the function and all it
#: calls, measured with ``-fstack-usage -fcallgraph-info=su`` and nxtOSEK's own flags on the
#: daniel-contrib/nxtOSEK tree (ecrobot/c/ecrobot_bluetooth.c, ecrobot_interface.c;
#: lejos_nxj/src/nxtvm/platform/nxt/bt.c, systick.c, nxt_motors.c, uart.c, aic.c;
#: toppers_osek/kernel/task_manage.c, alarm.c) with arm-none-eabi-gcc 12.2 (docs/nxt.md).
#: The kernel services that dispatch also push the dispatcher's r4-r11, lr (36 B) on the
#: caller's stack (cpu_support.S ``dispatch``), included here.
NXTOSEK_STACK = {
    # ecrobot_init_bt_slave > ecrobot_get_bt_device_address > open_bt_stream > send_bt_command
    # > bt_send > memcpy: 120 + 56 + 16 + 16 + 24 + 20
    "ecrobot_init_bt_slave": 252,
    "ecrobot_get_bt_status": 0,
    "ecrobot_term_bt_connection": 76,     # > send_bt_command > bt_send > memcpy
    "ecrobot_send_bt": 60,                # > bt_write > memcpy
    "ecrobot_read_bt": 40,                # > bt_read
    "ecrobot_send_bt_packet": 60,
    "ecrobot_read_bt_packet": 48,         # > bt_receive
    "ecrobot_get_motor_rev": 8,
    "ecrobot_set_motor_speed": 24,        # > nxt_motor_set_speed > nxt_avr_set_motor
    "systick_get_ms": 0,
    "systick_wait_ms": 8,
    "ActivateTask": 64 + 36,              # > make_active > make_runnable, + dispatch
    "TerminateTask": 64 + 36,
}


class StackProofError(NhgenError):
    """The stack of a task cannot be bounded, or its bound does not fit its STACKSIZE."""


@dataclass
class Node:
    name: str
    frame: int | None          # None: declared only (an external callee)
    qualifier: str = "static"
    calls: tuple[str, ...] = ()


_NODE = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
_EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')
_FRAME = re.compile(r"\\n(\d+) bytes \((\w+)\)")


def parse_callgraph(text: str) -> tuple[dict[str, tuple[str, int | None, str]], list[tuple[str, str]]]:
    """A gcc ``.ci`` file: {title: (function name, frame bytes or None, qualifier)}, edges."""
    nodes = {}
    for title, label in _NODE.findall(text):
        name = label.split("\\n", 1)[0]
        m = _FRAME.search(label)
        nodes[title] = (name, int(m.group(1)) if m else None, m.group(2) if m else "")
    return nodes, _EDGE.findall(text)


def load_callgraphs(files) -> dict[str, Node]:
    """Merge the ``.ci`` graphs of an app's objects: a declared-only callee resolves to the
    function of that name defined in another object."""
    defined: dict[str, Node] = {}
    titles: dict[str, str] = {}
    edges: list[tuple[str, str]] = []
    for f in files:
        nodes, e = parse_callgraph(Path(f).read_text())
        for title, (name, frame, qual) in nodes.items():
            titles[title] = title if frame is not None else name
            if frame is not None:
                defined[title] = Node(name, frame, qual)
        edges += e
    # a global function's title is its name; a static one's is "file:name"
    calls: dict[str, list[str]] = {}
    for src, dst in edges:
        calls.setdefault(src, []).append(titles.get(dst, dst))
    for title, node in defined.items():
        node.calls = tuple(dict.fromkeys(calls.get(title, [])))
    return defined


_PUSH = re.compile(r"\b(push|stmfd|stmdb)\s+(sp!,\s*)?\{([^}]*)\}")
_SUBSP = re.compile(r"\bsub\s+sp,\s*(sp,\s*)?#(\d+)")
_CALL = re.compile(r"\bbl[x]?\s+[0-9a-f]+\s+<([^>+]+)>")
_FUNC = re.compile(r"^[0-9a-f]+ <([^>]+)>:$")
_ADDR_FUNC = re.compile(r"^([0-9a-f]+) <([^>]+)>:$")


def _regs(lst: str) -> int:
    n = 0
    for part in lst.split(","):
        part = part.strip()
        if "-" in part:
            a, b = (int(x.strip().lstrip("r")) for x in part.split("-"))
            n += b - a + 1
        elif part:
            n += 1
    return n


def image_frames(elf: Path) -> dict[str, Node]:
    """Frames of the functions of a linked image read from their code (for libgcc and newlib,
    which carry no ``.su``): every ``push``/``stmfd sp!`` and ``sub sp, #n`` of the function,
    and its ``bl`` callees."""
    out = gcc.run(["arm-none-eabi-objdump", "-d", "--no-show-raw-insn", str(elf)], "arm-none-eabi-objdump").stdout
    # objdump labels an address with one of its names: __aeabi_fadd and __addsf3 are one function
    aliases: dict[int, list[str]] = {}
    for name, value in function_symbols(elf).items():
        aliases.setdefault(value & ~1, []).append(name)
    labels = {}
    for line in out.splitlines():
        m = _ADDR_FUNC.match(line.strip())
        if m:
            labels[m.group(2)] = int(m.group(1), 16)
    nodes: dict[str, Node] = {}
    cur = None
    frame, calls = 0, []
    for line in out.splitlines():
        m = _FUNC.match(line.strip())
        if m:
            if cur is not None:
                nodes[cur] = Node(cur, frame, "static", tuple(dict.fromkeys(calls)))
            cur, frame, calls = m.group(1), 0, []
            continue
        if cur is None:
            continue
        p = _PUSH.search(line)
        if p:
            frame += 4 * _regs(p.group(3))
        s = _SUBSP.search(line)
        if s:
            frame += int(s.group(2))
        c = _CALL.search(line)
        if c and c.group(1) != cur:
            calls.append(c.group(1))
    if cur is not None:
        nodes[cur] = Node(cur, frame, "static", tuple(dict.fromkeys(calls)))
    for label, addr in labels.items():
        for other in aliases.get(addr, []):
            if other not in nodes and label in nodes:
                nodes[other] = nodes[label]
    return nodes


@dataclass
class TaskStack:
    task: str
    stack: int
    own: int
    worst: int
    path: str

    @property
    def margin(self) -> float:
        return 1.0 - self.worst / self.stack

    def as_dict(self) -> dict:
        return {"task": self.task, "stack": self.stack, "own": self.own, "isr_frame": ISR_FRAME,
                "worst": self.worst, "margin": round(self.margin, 4), "path": self.path}


def worst_path(entry: str, graph: dict[str, Node], image: dict[str, Node]) -> tuple[int, list[str]]:
    """Deepest stack from ``entry``: (bytes, the path).  Refuses recursion, dynamic frames and
    callees that nothing bounds."""
    memo: dict[str, tuple[int, list[str]]] = {}
    by_name = {n.name: t for t, n in graph.items()}

    def resolve(key: str):
        if key in NXTOSEK_STACK:
            return None
        if key in graph:
            return graph[key]
        if key in by_name:
            return graph[by_name[key]]
        if key in image:
            return image[key]
        raise StackProofError(f"stack proof: {key} (called on the path from {entry}) has no known stack bound")

    def depth(key: str, onpath: tuple[str, ...]) -> tuple[int, list[str]]:
        if key in memo:
            return memo[key]
        if key in onpath:
            raise StackProofError(f"stack proof: recursion through {key} (from {entry}): no static bound")
        node = resolve(key)
        if node is None:
            res = (NXTOSEK_STACK[key], [f"{key} {NXTOSEK_STACK[key]} (nxtOSEK)"])
        else:
            if node.qualifier and node.qualifier != "static" and node.qualifier != "bounded":
                raise StackProofError(f"stack proof: {node.name} has a {node.qualifier} frame: no static bound")
            best, best_path = 0, []
            for callee in node.calls:
                d, p = depth(callee, onpath + (key,))
                if d > best:
                    best, best_path = d, p
            res = (node.frame + best, [f"{node.name} {node.frame}"] + best_path)
        memo[key] = res
        return res

    return depth(entry, ())


def prove_stacks(app, ci_files, elf: Path) -> list[TaskStack]:
    """Every task's worst case against its STACKSIZE; raises on a margin below MIN_MARGIN."""
    graph = load_callgraphs(ci_files)
    image = image_frames(elf)
    out = []
    for t in app.tasks:
        own, path = worst_path(f"TaskMain{t['name']}", graph, image)
        worst = own + ISR_FRAME
        out.append(TaskStack(t["name"], t["stack"], own, worst, " > ".join(path) + f" + interrupt {ISR_FRAME}"))
    bad = [s for s in out if s.margin < MIN_MARGIN]
    if bad:
        s = bad[0]
        raise StackProofError(
            f"task {s.task}: worst stack {s.worst} B ({s.own} B on its deepest path + {ISR_FRAME} B interrupt "
            f"frames) leaves {s.margin:.0%} of its STACKSIZE {s.stack} B, below the {MIN_MARGIN:.0%} margin; "
            f"raise stack_bytes.{s.task.lower()} to at least {_round_up(s.worst / (1 - MIN_MARGIN))} "
            f"in {app.source_text} (path: {s.path})")
    return out


def _round_up(x: float, q: int = 8) -> int:
    return int(-(-int(x + 0.999) // q) * q)
