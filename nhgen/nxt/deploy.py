"""``nhgen deploy nxt``: generate an nxtOSEK app, prove its timing and stacks, build and upload it.

Order of work, so that nothing is half-written: load and validate the app
description, check the build's preconditions (the nxtOSEK tree, the toolchain),
render every file in memory, scan the controller C, measure the control step on
an emulated ARM7TDMI (instructions, cycles from the TRM timings) and refuse a
period that is too short, prove every task's stack, and only then write.  With an
nxtOSEK tree (``--nxtosek DIR`` or ``NXTOSEK``) the app is built with ``make all``
in a staging folder first: a failed build or an image that does not fit leaves the
output folder as it was.  Uploading needs the optional ``nxt-python`` package.
"""
from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ArgumentError, NhgenError
from ..fileio import atomic_write_tree
from ..toolchain import ToolError, ToolMissing, elf as elf_mod, gcc, have_tools
from .app import App, load_app, render_app
from . import build, cycles, stack

#: the NXT's memories (AT91SAM7S256): an RXE image is loaded into and runs from the SRAM
RAM_LIMIT = 64 * 1024
FLASH_LIMIT = 256 * 1024
#: the files ecrobot.mak regenerates with sg.exe when they are older than the OIL file
KERNEL_FILES = ("kernel_cfg.c", "kernel_id.h", "implementation.oil")
MAKE_TIMEOUT_S = 600


@dataclass
class DeployResult:
    app: App
    out: Path
    files: list[str]
    timing: dict | None = None
    stacks: list[dict] = field(default_factory=list)
    stack_note: str = ""
    built: Path | None = None
    build_note: str = ""
    sizes: dict = field(default_factory=dict)
    uploaded: bool = False
    next_steps: list[str] = field(default_factory=list)


def check_out_dir(out: Path) -> None:
    """An output directory that exists as a file, or cannot be created or written, is refused up front."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ArgumentError("--out", f"{out} exists and is not a directory")
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ArgumentError("--out", f"directory {probe} is not writable")
    try:    # access() says yes to root everywhere, also in /proc: try it (the probe file vanishes)
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as exc:
        raise ArgumentError("--out", f"directory {probe} is not writable ({exc.strerror or exc})") from None


def measure_timing(app: App, files: dict[str, str]) -> dict | None:
    """Instructions, ARM7TDMI cycles and stack bytes per control step on the emulated
    ARM7TDMI; None if the toolchain is missing."""
    if not have_tools("arm-none-eabi-gcc", "py:unicorn", "py:elftools"):
        return None
    with tempfile.TemporaryDirectory(prefix="nhgen-nxt-timing-") as tmp:
        d = Path(tmp) / "app"
        d.mkdir()
        for name, text in files.items():
            (d / name).write_text(text)
        elf = build.build_replay_arm(d, Path(tmp) / "replay.elf")
        counts = cycles.count_control_step(elf, app.manifest(), code_in_flash=app.timing["code_in_flash"])
        comm = cycles.count_comm_step(elf, app.manifest())
    worst = max(counts, key=lambda c: c.cycles_max)
    t = cycles.step_time_s(worst.cycles_max, app.timing)
    period = app.period_ms / 1000.0
    budget = period * app.timing["max_utilisation"]
    return {
        "instructions": {c.mode: {"mean": round(c.mean, 1), "max": c.max} for c in counts},
        "cycles": {c.mode: {"mean": round(c.cycles_mean, 1), "max": c.cycles_max,
                            "time_us": round(cycles.step_time_s(c.cycles_max, app.timing) * 1e6, 1),
                            "utilisation": round(cycles.step_time_s(c.cycles_max, app.timing) / period, 4)}
                   for c in counts},
        "stack_bytes": {c.mode: c.stack_max for c in counts},
        "comm_task": {"step_cycles": comm.step_cycles, "packet_cycles": comm.packet_cycles, "packets": comm.packets,
                      "worst_cycles": comm.worst_cycles,
                      "time_us": round(cycles.step_time_s(comm.worst_cycles, app.timing) * 1e6, 1),
                      "utilisation": round(cycles.step_time_s(comm.worst_cycles, app.timing)
                                           / (app.comm_period_ms / 1000.0), 4)},
        "worst_mode": worst.mode,
        "worst_instructions": worst.max,
        "worst_cycles": worst.cycles_max,
        "cycles_per_instruction": round(worst.cycles_max / worst.max, 3),
        "memory": "flash (1 wait state) for code" if app.timing["code_in_flash"] else "SRAM (no wait state)",
        "cpu_hz": app.timing["cpu_hz"],
        "step_time_us": round(t * 1e6, 1),
        "budget_us": round(budget * 1e6, 1),
        "utilisation": round(t / period, 4),
    }


def upload_rxe(rxe: Path) -> None:
    try:
        import nxt.locator  # type: ignore
    except ImportError:
        raise NhgenError("--upload needs the nxt-python package: pip install 'nhgen[upload]'") from None
    data = rxe.read_bytes()
    try:
        with nxt.locator.find() as brick:
            with brick.open_file(rxe.name, "wb", len(data)) as fh:
                fh.write(data)
    except Exception as exc:  # nxt-python raises its own errors for a missing brick
        if type(exc).__name__ == "BrickNotFoundError":
            raise NhgenError(f"--upload: no NXT brick found over USB or Bluetooth (switch it on, plug it in; "
                             f"{rxe} is built and can be uploaded later)") from None
        raise NhgenError(f"--upload: cannot upload {rxe.name}: {exc}") from None


def check_nxtosek(tree: str, source: str) -> Path:
    """An nxtOSEK tree has ecrobot/ecrobot.mak and the kernel sources it includes."""
    root = Path(tree)
    if not root.is_dir():
        raise ArgumentError(source, f"{tree} is not a directory (expected an nxtOSEK tree)")
    for rel in ("ecrobot/ecrobot.mak", "ecrobot/tool_gcc.mak", "toppers_osek/kernel"):
        if not (root / rel).exists():
            raise ArgumentError(source, f"{tree} is not an nxtOSEK tree (no {rel})")
    return root


def set_build_order_mtimes(out: Path, names, t0: float | None = None) -> None:
    """Every file dated in the past, the kernel files one second after the OIL file: ecrobot.mak
    then sees kernel_cfg.c, kernel_id.h and implementation.oil up to date and never runs
    sg.exe (wine)."""
    t0 = time.time() if t0 is None else t0
    for n in names:
        t = t0 - 1.0 if n in KERNEL_FILES else t0 - 2.0
        os.utime(out / n, (t, t))


def prove_stacks(app: App, files: dict[str, str]) -> tuple[list[dict], str]:
    """The stack proof of every task (nhgen.nxt.stack); ([], why) when the toolchain is missing."""
    if not have_tools("arm-none-eabi-gcc", "arm-none-eabi-objdump", "py:elftools"):
        return [], "needs arm-none-eabi-gcc, arm-none-eabi-objdump and pyelftools"
    with tempfile.TemporaryDirectory(prefix="nhgen-nxt-stack-") as tmp:
        d = Path(tmp) / "app"
        d.mkdir()
        for name, text in files.items():
            (d / name).write_text(text)
        rep = build.cross_compile(d, Path(tmp) / "obj")
        return [s.as_dict() for s in stack.prove_stacks(app, rep.callgraphs, rep.elf)], ""


def _first_error(text: str) -> str:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return next((ln for ln in lines if "error" in ln.lower() or "***" in ln), lines[-1] if lines else "(no output)")


def run_make(d: Path, tree: str) -> None:
    """``make all NXTOSEK=tree`` in ``d``; a failure is one line, its first error."""
    if shutil.which("make") is None:
        raise ToolMissing("make not found on PATH (Debian: apt-get install make)")
    try:
        proc = subprocess.run(["make", "-C", str(d), "all", f"NXTOSEK={tree}"], capture_output=True, text=True,
                              timeout=MAKE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise NhgenError(f"make all did not finish in {MAKE_TIMEOUT_S} s") from None
    if proc.returncode != 0:
        raise NhgenError(f"make all failed: {_first_error(proc.stderr + proc.stdout)}")


#: the NXT's SRAM, where an RXE image is loaded and runs (ecrobot_rxe.ld)
SRAM = (0x00200000, 0x00210000)


def image_sizes(d: Path, name: str) -> dict:
    """The .rxe file size, and the SRAM the image takes: every section in the SRAM (code,
    data, bss, the task and system stacks) except ``.heap_area``, the free rest of the SRAM
    that ecrobot_rxe.ld hands to malloc (generated apps allocate statically)."""
    rxe = d / f"{name}.rxe"
    elf_path = d / f"{name}_rxe.elf"
    if not rxe.is_file() or not elf_path.is_file():
        raise NhgenError(f"make all wrote no {rxe.name} / {elf_path.name}")
    secs = [s for s in elf_mod.alloc_sections(elf_path) if SRAM[0] <= s[1] < SRAM[1] and s[0] != ".heap_area"]
    text = sum(n for sec, _, n, bits in secs if bits and sec not in (".data",))
    data = sum(n for sec, _, n, bits in secs if sec == ".data")
    bss = sum(n for sec, _, n, bits in secs if not bits)
    return {"rxe": rxe.stat().st_size, "flash_limit": FLASH_LIMIT, "ram": text + data + bss, "ram_limit": RAM_LIMIT,
            "text": text, "data": data, "bss": bss}


def deploy_nxt(app_name: str, out: str | Path, *, dry_run: bool = False, upload: bool = False,
               period_ms: int | None = None, generated: str | Path | None = None,
               nxtosek: str | None = None, start: str | None = None, check_timing: bool = True) -> DeployResult:
    out = Path(out)
    gen = Path(generated) if generated else None
    app = load_app(app_name, period_ms=period_ms, generated=gen, start=start)
    check_out_dir(out)
    # the build and upload preconditions are checked before anything is written
    source = "--nxtosek" if nxtosek else "NXTOSEK"
    tree = nxtosek if nxtosek else os.environ.get("NXTOSEK", "")
    if upload and (dry_run or not tree):
        raise ArgumentError("--upload", "needs a built .rxe: give an nxtOSEK tree (--nxtosek DIR or NXTOSEK) "
                                        "and no --dry-run")
    build_now = bool(tree) and not dry_run
    if build_now:
        check_nxtosek(tree, source)
        gcc.check_arm_flags()
    files = render_app(app, gen)
    timing = measure_timing(app, files) if check_timing else None
    if timing is not None and timing["step_time_us"] > timing["budget_us"]:
        raise ArgumentError(
            "--period",
            f"{app.period_ms} ms is too short for app {app.name}: the control step takes up to "
            f"{timing['worst_instructions']} instructions, {timing['worst_cycles']} ARM7TDMI cycles "
            f"(mode {timing['worst_mode']}) = {timing['step_time_us']:.0f} us at {timing['cpu_hz'] / 1e6:g} MHz, "
            f"over the {timing['budget_us']:.0f} us budget ({app.timing['max_utilisation']:.0%} of the period)")
    if timing is not None and timing["comm_task"]["utilisation"] > app.timing["max_utilisation"]:
        c = timing["comm_task"]
        raise ArgumentError(
            "app.comm_period_ms", f"{app.comm_period_ms} ms is too short for app {app.name}'s communication task: "
            f"up to {c['worst_cycles']} ARM7TDMI cycles ({c['packets']} frames and a telemetry send) = "
            f"{c['time_us']:.0f} us, over {app.timing['max_utilisation']:.0%} of the period")
    stacks, stack_note = prove_stacks(app, files) if check_timing else ([], "not checked")
    res = DeployResult(app=app, out=out, files=sorted(files), timing=timing, stacks=stacks, stack_note=stack_note)

    make = f"make -C {shlex.quote(str(out))} all NXTOSEK={shlex.quote(tree or '/path/to/nxtOSEK')}"
    rxe = out / f"{app.name}.rxe"
    upload_cmd = (f"python -c \"import nxt.locator; b = nxt.locator.find(); d = open('{rxe}', 'rb').read(); "
                  f"f = b.open_file('{rxe.name}', 'wb', len(d)); f.write(d); f.close()\"")
    if not build_now:
        atomic_write_tree({out / name: text for name, text in files.items()}, argument="--out")
        set_build_order_mtimes(out, files)
        res.build_note = ("not run (--dry-run)" if dry_run else
                          "not run: NXTOSEK is not set (set NXTOSEK=/path/to/nxtOSEK or pass --nxtosek DIR "
                          "to build the .rxe here)")
        res.next_steps = [make, upload_cmd + "   # or NeXTTool /COM=usb -download=" + rxe.name]
        return res

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.nhgen-build-", dir=out.parent))
    try:
        for name, text in files.items():
            (staging / name).write_text(text)
        set_build_order_mtimes(staging, files)
        try:
            run_make(staging, tree)
        except NhgenError as exc:
            keep = "the previous build in it is kept" if out.exists() else "nothing was written"
            raise NhgenError(f"{exc} (building {out}; {keep})") from None
        sizes = image_sizes(staging, app.name)
        if sizes["ram"] > RAM_LIMIT or sizes["rxe"] > FLASH_LIMIT:
            raise NhgenError(f"{app.name}.rxe does not fit the NXT: RAM {sizes['ram']} B of {RAM_LIMIT} B, "
                             f"file {sizes['rxe']} B of {FLASH_LIMIT} B flash; nothing written to {out}")
        products = {n: (staging / n).read_bytes() for n in (f"{app.name}.rxe", f"{app.name}_rxe.elf",
                                                              f"{app.name}_rxe.map") if (staging / n).is_file()}
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    atomic_write_tree({**{out / n: t for n, t in files.items()}, **{out / n: b for n, b in products.items()}},
                      argument="--out")
    t0 = time.time()
    set_build_order_mtimes(out, files, t0)
    for n in products:
        os.utime(out / n, (t0, t0))
    res.built = rxe
    res.sizes = sizes
    res.build_note = f"ran make all against {tree} ({source})"
    if upload:
        upload_rxe(rxe)
        res.uploaded = True
    else:
        res.next_steps = [upload_cmd]
    return res
