"""``nhgen deploy nxt``: generate an nxtOSEK app, check its timing, build and upload it.

Order of work, so that nothing is half-written: load and validate the app
description, render every file in memory, scan the controller C, measure the
control step's instruction count on an emulated ARM7TDMI (when the ARM
toolchain is installed) and refuse a period that is too short, and only then
write the app directory atomically.  Building needs an nxtOSEK tree
(``NXTOSEK``); uploading needs the optional ``nxt-python`` package.
"""
from __future__ import annotations

import os
import shlex
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ArgumentError, NhgenError
from ..fileio import atomic_write_tree
from .app import App, load_app, render_app
from ..toolchain import have_tools
from . import build, cycles


@dataclass
class DeployResult:
    app: App
    out: Path
    files: list[str]
    timing: dict | None = None
    built: Path | None = None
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
        raise NhgenError(f"--upload: cannot upload {rxe.name}: {exc}") from None


def deploy_nxt(app_name: str, out: str | Path, *, dry_run: bool = False, upload: bool = False,
               period_ms: int | None = None, generated: str | Path | None = None,
               nxtosek: str | None = None, check_timing: bool = True) -> DeployResult:
    out = Path(out)
    app = load_app(app_name, period_ms=period_ms, generated=Path(generated) if generated else None)
    check_out_dir(out)
    # the build and upload preconditions are checked before anything is written
    nxtosek = nxtosek if nxtosek is not None else os.environ.get("NXTOSEK")
    if upload and not dry_run and not nxtosek:
        raise NhgenError("--upload needs a built .rxe: set NXTOSEK to an nxtOSEK tree")
    if nxtosek and not dry_run and not (Path(nxtosek) / "ecrobot" / "ecrobot.mak").is_file():
        raise ArgumentError("NXTOSEK", f"{nxtosek} is not an nxtOSEK tree (no ecrobot/ecrobot.mak)")
    files = render_app(app, Path(generated) if generated else None)
    timing = measure_timing(app, files) if check_timing else None
    if timing is not None and timing["step_time_us"] > timing["budget_us"]:
        raise ArgumentError(
            "--period",
            f"{app.period_ms} ms is too short for app {app.name}: the control step takes up to "
            f"{timing['worst_instructions']} instructions, {timing['worst_cycles']} ARM7TDMI cycles "
            f"(mode {timing['worst_mode']}) = {timing['step_time_us']:.0f} us at {timing['cpu_hz'] / 1e6:g} MHz, "
            f"over the {timing['budget_us']:.0f} us budget "
            f"({app.timing['max_utilisation']:.0%} of the period)")
    atomic_write_tree({out / name: text for name, text in files.items()}, argument="--out")
    res = DeployResult(app=app, out=out, files=sorted(files), timing=timing)

    make = f"make -C {shlex.quote(str(out))} all NXTOSEK={shlex.quote(nxtosek or '/path/to/nxtOSEK')}"
    rxe = out / f"{app.name}.rxe"
    upload_cmd = (f"python -c \"import nxt.locator; b = nxt.locator.find(); d = open('{rxe}', 'rb').read(); "
                  f"f = b.open_file('{rxe.name}', 'wb', len(d)); f.write(d); f.close()\"")
    if dry_run or not nxtosek:
        res.next_steps = [make, upload_cmd + "   # or NeXTTool /COM=usb -download=" + rxe.name]
        return res
    proc = subprocess.run(["make", "-C", str(out), "all", f"NXTOSEK={nxtosek}"], capture_output=True, text=True)
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).strip().splitlines()
        first = next((l for l in lines if "error" in l.lower()), lines[-1] if lines else "")
        raise NhgenError(f"make all failed in {out}: {first}")
    res.built = rxe
    if upload:
        upload_rxe(rxe)
        res.uploaded = True
    else:
        res.next_steps = [upload_cmd]
    return res
