"""The CPU this process runs on: its model name and the class of vector/matrix instructions it has.

    from runtime.cpuinfo import cpu_info, isa_class
    cpu_info()                       # {"model": "Intel(R) Xeon(R) ...", "isa_class": "AMX", "flags": [...], "cores": 2}
    isa_class({"avx2", "avx_vnni"})  # "AVX2+VNNI"

`isa_class` is a pure function of a set of /proc/cpuinfo flag names (Linux's spelling), so it
can be tested with any flag set. The classes, from the most capable down (the first that holds
wins):

    AMX                 amx_tile with amx_bf16 or amx_int8 (Sapphire Rapids and later)
    AVX-512+BF16/VNNI   avx512f with avx512_bf16 or avx512_vnni (Cascade/Cooper/Ice Lake, Zen 4)
    AVX-512             avx512f
    AVX2+VNNI           avx2 with avx_vnni (Alder Lake and later client cores)
    AVX2                avx2
    x86-64              any other x86 flag set
    <machine>           no x86 flags at all: platform.machine(), e.g. "aarch64"

Standard library only.
"""

from __future__ import annotations

import os
import platform
from collections.abc import Iterable
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")
ISA_CLASSES = ("AMX", "AVX-512+BF16/VNNI", "AVX-512", "AVX2+VNNI", "AVX2", "x86-64")
# Keys of /proc/cpuinfo that hold the CPU's name, in order of preference (x86, then ARM and others).
_MODEL_KEYS = ("model name", "hardware", "processor", "cpu model", "cpu")
_X86_MARKERS = {"sse", "sse2", "lm", "cx8", "fpu"}  # flags every x86-64 CPU lists


def isa_class(flags: Iterable[str], machine: str | None = None) -> str:
    """The ISA class (one of ISA_CLASSES, or `machine`) of a set of /proc/cpuinfo flag names.

    machine: what to answer for a flag set with no x86 flag (default platform.machine()).
    """
    f = {str(x).strip().lower() for x in flags}
    if "amx_tile" in f and ({"amx_bf16", "amx_int8"} & f):
        return "AMX"
    if "avx512f" in f:
        return "AVX-512+BF16/VNNI" if {"avx512_bf16", "avx512_vnni"} & f else "AVX-512"
    if "avx2" in f:
        return "AVX2+VNNI" if "avx_vnni" in f else "AVX2"
    if f & (_X86_MARKERS | {"avx", "sse4_2", "ssse3"}):
        return "x86-64"
    return machine or platform.machine() or "unknown"


def parse_cpuinfo(text: str) -> tuple[str | None, set[str]]:
    """(model name or None, flags) of the text of /proc/cpuinfo (its first processor block).

    The flags are x86's "flags" line or ARM's "Features" line.
    """
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if "flags" in fields or "features" in fields:
                break  # the first processor's block is enough
            continue
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip().lower(), value.strip())
    model = next((fields[k] for k in _MODEL_KEYS if fields.get(k) and not fields[k].isdigit()), None)
    flags = set((fields.get("flags") or fields.get("features") or "").split())
    return model, flags


def cpu_flags(path=CPUINFO) -> set[str]:
    """This machine's CPU flags (empty where /proc/cpuinfo does not exist)."""
    try:
        return parse_cpuinfo(Path(path).read_text())[1]
    except OSError:
        return set()


def cpu_info(path=CPUINFO) -> dict:
    """{"model": name, "isa_class": isa_class(flags), "flags": sorted flags, "cores": CPUs this process may use}."""
    try:
        model, flags = parse_cpuinfo(Path(path).read_text())
    except OSError:
        model, flags = None, set()
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return {
        "model": model or platform.processor() or platform.machine() or "unknown",
        "isa_class": isa_class(flags),
        "flags": sorted(flags),
        "cores": cores,
    }
