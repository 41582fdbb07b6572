"""ELF facts read with pyelftools: the ARM build attributes, function symbols, loadable
segments and the size of each kind of section."""
from __future__ import annotations

from pathlib import Path

from . import ToolError, need_module

#: Tag_CPU_arch values of the ARM ELF ABI (addenda, "Build attributes")
CPU_ARCH_NAMES = {0: "Pre-v4", 1: "v4", 2: "v4T", 3: "v5T", 4: "v5TE", 5: "v5TEJ", 6: "v6", 7: "v6KZ",
                  8: "v6T2", 9: "v6K", 10: "v7", 11: "v6-M", 12: "v6S-M", 13: "v7E-M", 14: "v8"}


def _open(path: Path):
    need_module("elftools", "reading ELF files")
    from elftools.common.exceptions import ELFError
    from elftools.elf.elffile import ELFFile

    fh = open(path, "rb")
    try:
        return fh, ELFFile(fh)
    except ELFError as exc:
        fh.close()
        raise ToolError(f"{path}: not an ELF file: {exc}") from None


def attributes(path: Path) -> dict[str, object]:
    """The public ``aeabi`` build attributes: {``TAG_CPU_ARCH``: 2, ...}."""
    fh, ef = _open(path)
    with fh:
        sec = ef.get_section_by_name(".ARM.attributes")
        out: dict[str, object] = {}
        if sec is None:
            return out
        for sub in sec.iter_subsections():
            for subsub in sub.iter_subsubsections():
                for a in subsub.iter_attributes():
                    out[a.tag] = a.value
        return out


def cpu_arch(path: Path) -> str:
    """``Tag_CPU_arch`` by its ABI name (``v4T`` for the ARM7TDMI), ``?`` when absent."""
    v = attributes(path).get("TAG_CPU_ARCH")
    return CPU_ARCH_NAMES.get(v, "?") if v is not None else "?"


def function_symbols(path: Path) -> dict[str, int]:
    """{name: value} of every STT_FUNC symbol (a Thumb function has bit 0 set)."""
    fh, ef = _open(path)
    with fh:
        tab = ef.get_section_by_name(".symtab")
        if tab is None:
            raise ToolError(f"{path}: no symbol table")
        return {s.name: s["st_value"] for s in tab.iter_symbols() if s["st_info"]["type"] == "STT_FUNC" and s.name}


def load_segments(path: Path) -> list[tuple[int, int, bytes]]:
    """(virtual address, memory size, file bytes) of every PT_LOAD segment."""
    fh, ef = _open(path)
    with fh:
        return [(seg["p_vaddr"], seg["p_memsz"], seg.data()) for seg in ef.iter_segments()
                if seg["p_type"] == "PT_LOAD" and seg["p_memsz"] > 0]


def readonly_ranges(path: Path) -> list[tuple[int, int]]:
    """[lo, hi) address ranges of the allocated, read-only sections (code, constants)."""
    from elftools.elf.constants import SH_FLAGS

    fh, ef = _open(path)
    with fh:
        return [(s["sh_addr"], s["sh_addr"] + s["sh_size"]) for s in ef.iter_sections()
                if s["sh_flags"] & SH_FLAGS.SHF_ALLOC and not s["sh_flags"] & SH_FLAGS.SHF_WRITE and s["sh_size"]]


def alloc_sections(path: Path) -> list[tuple[str, int, int, bool]]:
    """(name, address, size, takes file bytes) of every allocated section."""
    from elftools.elf.constants import SH_FLAGS

    fh, ef = _open(path)
    with fh:
        return [(s.name, s["sh_addr"], s["sh_size"], s["sh_type"] != "SHT_NOBITS") for s in ef.iter_sections()
                if s["sh_flags"] & SH_FLAGS.SHF_ALLOC and s["sh_size"]]


def section_sizes(path: Path) -> dict[str, int]:
    """text (code, read-only data, unwind tables), data and bss, in bytes, of the allocated sections."""
    from elftools.elf.constants import SH_FLAGS

    fh, ef = _open(path)
    with fh:
        text = data = bss = 0
        for s in ef.iter_sections():
            if not s["sh_flags"] & SH_FLAGS.SHF_ALLOC:
                continue
            n = s["sh_size"]
            if s["sh_type"] == "SHT_NOBITS":
                bss += n
            elif s["sh_flags"] & SH_FLAGS.SHF_WRITE:
                data += n
            else:
                text += n
        return {"text": text, "data": data, "bss": bss}
