"""Finding and running ``arm-none-eabi-gcc`` and the host C compiler with the project's flags."""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from . import ToolError, need

ARM_CC = "arm-none-eabi-gcc"
HOST_CC = "gcc"

#: the project's warning flags for generated controller C (host and ARM)
WARN_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wdouble-promotion", "-Wcast-align=strict", "-Werror",
              "-ffp-contract=off"]
#: ARMv4T (ARM7TDMI), Thumb, soft float: the NXT's CPU
ARM_FLAGS = ["-mcpu=arm7tdmi", "-mthumb", "-mthumb-interwork", "-mfloat-abi=soft", "-Os"]
HOST_FLAGS = ["-O2"]

#: nxtOSEK's own compiler flags (ecrobot/tool_gcc.mak)
NXTOSEK_FLAGS = ["-ffreestanding", "-fsigned-char", "-mcpu=arm7tdmi", "-Os", "-mthumb", "-mthumb-interwork",
                 "-ffunction-sections", "-fdata-sections", "-std=gnu99", "-Wall",
                 "-Werror-implicit-function-declaration"]
#: the extra flags of ecrobot/tool_gcc.mak's WARNING/C_OPT lines: ``-Winline`` with a large
#: inlining budget, so that every ``inline`` the compiler refuses is reported
NXTOSEK_INLINE_FLAGS = ["-Winline", "--param", "max-inline-insns-single=1000"]
#: the project's stricter checks on top of nxtOSEK's flags
STRICT_FLAGS = ["-Wextra", "-Wcast-align=strict", "-Wdouble-promotion", "-Werror", "-ffp-contract=off",
                "-mfloat-abi=soft"]
#: the NXT app logic built for the host (simulation and replay harnesses)
NXT_HOST_FLAGS = ["-std=gnu99", "-O2", "-Wall", "-Wextra", "-Wdouble-promotion", "-Werror", "-ffp-contract=off",
                  "-fno-fast-math", "-fsigned-char"]


def arm_cc() -> str:
    return need(ARM_CC)


def host_cc() -> str:
    """The system ``cc`` (or ``gcc``)."""
    return shutil.which("cc") or need(HOST_CC)


def run(cmd, what: str | None = None, cwd: Path | None = None, **kw) -> subprocess.CompletedProcess:
    """Run a tool; on failure raise :class:`ToolError` with its first error (or warning) line."""
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, **kw)
    if res.returncode != 0:
        lines = (res.stderr or res.stdout).strip().splitlines()
        first = next((ln for ln in lines if "error" in ln or "warning" in ln), lines[0] if lines else "")
        raise ToolError(f"{what or ' '.join(map(str, cmd[:2]))} failed: {first.strip()[:2000]}")
    return res


#: flags an nxtOSEK build with the project's checks needs from arm-none-eabi-gcc (gcc 10 or newer)
NEEDED_FLAGS = ["-Wcast-align=strict", "-fcallgraph-info=su", "-fstack-usage"]


def check_arm_flags() -> None:
    """A one-line error when arm-none-eabi-gcc is too old for the project's flags."""
    import tempfile

    cc = arm_cc()
    with tempfile.TemporaryDirectory(prefix="nhgen-cc-probe-") as tmp:
        src = Path(tmp) / "probe.c"
        src.write_text("int nh_probe(int x) { return x + 1; }\n")
        res = subprocess.run([cc, *NXTOSEK_FLAGS, *NXTOSEK_INLINE_FLAGS, *STRICT_FLAGS, *NEEDED_FLAGS, "-c", str(src),
                              "-o", str(Path(tmp) / "probe.o")], capture_output=True, text=True, cwd=tmp)
        if res.returncode != 0:
            ver = subprocess.run([cc, "-dumpversion"], capture_output=True, text=True).stdout.strip() or "?"
            first = next((ln for ln in res.stderr.splitlines() if "error" in ln), res.stderr.strip()[:200])
            raise ToolError(f"{ARM_CC} {ver} is too old for the project's flags "
                            f"({' '.join(NEEDED_FLAGS)}; gcc 10 or newer): {first.strip()}")


def compile_objects(sources, include_dirs, out_dir: Path, target: str) -> list[Path]:
    """Compile each source to an object with the warning flags (``target`` 'host' or 'arm')."""
    cc = need(HOST_CC) if target == "host" else arm_cc()
    flags = WARN_FLAGS + (HOST_FLAGS if target == "host" else ARM_FLAGS)
    objs = []
    for src in sources:
        obj = Path(out_dir) / (Path(src).stem + f".{target}.o")
        run([cc, *flags, *[f"-I{d}" for d in include_dirs], "-c", str(src), "-o", str(obj)])
        objs.append(obj)
    return objs


def shared_library(sources, include_dirs, out: Path) -> Path:
    """Host shared library (``-fPIC -shared``) of generated C, with the warning flags."""
    run([need(HOST_CC), *WARN_FLAGS, *HOST_FLAGS, "-fPIC", "-shared", *[f"-I{d}" for d in include_dirs],
         *map(str, sources), "-o", str(out)])
    return Path(out)


#: the host batch library (``<bundle>_batch.c``): the warning flags, optimised for the host CPU.
#: ``-ffp-contract=off`` (in WARN_FLAGS) keeps it bit-exact with the float32 mirror.
HOST_BATCH_FLAGS = ["-O2", "-fPIC", "-shared"]


def host_compiler_id() -> str:
    """Path and version line of the host compiler (part of a compiled library's cache key)."""
    cc = host_cc()
    res = run([cc, "--version"], what=f"{cc} --version")
    return f"{cc}: {res.stdout.splitlines()[0] if res.stdout else '?'}"


def host_batch_library(source: Path, include_dirs, out: Path, defines=()) -> Path:
    """Build one generated ``<bundle>_batch.c`` as a host shared library (``-D`` ``defines``)."""
    run([host_cc(), *WARN_FLAGS, *HOST_BATCH_FLAGS, *[f"-D{d}" for d in defines],
         *[f"-I{d}" for d in include_dirs], str(source), "-o", str(out), "-lm"],
        what=f"host C build of {Path(source).name}")
    return Path(out)


def cached_build(target: Path, build) -> Path:
    """``target`` when it is already built; otherwise ``build(tmp, out)`` writes ``out`` in a
    temporary folder ``tmp`` beside it, which is moved into place atomically, so a cached library is
    always complete (also with concurrent builders).  Errors of ``build`` propagate; nothing is left."""
    target = Path(target)
    if target.is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="nhgen-build-", dir=target.parent) as tmp:
        out = Path(tmp) / target.name
        build(Path(tmp), out)
        os.replace(out, target)
    return target


def link(objs, exe: Path, target: str) -> Path:
    """Link a host program, or an ARM program with newlib semihosting (``--specs=rdimon.specs``)."""
    if target == "host":
        run([need(HOST_CC), *map(str, objs), "-o", str(exe)])
    else:
        run([arm_cc(), *ARM_FLAGS, "--specs=rdimon.specs", *map(str, objs), "-o", str(exe)])
    return Path(exe)


def run_host(exe: Path, stdin_text: str, timeout: float = 600) -> list[str]:
    return run([str(exe)], input=stdin_text, timeout=timeout).stdout.splitlines()
