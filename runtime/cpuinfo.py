"""The CPU this process runs on: its model name and the class of vector/matrix instructions it has.

    from runtime.cpuinfo import cpu_info, cpu_flags, isa_class
    cpu_info()                       # {"model": "Intel(R) Xeon(R) ...", "isa_class": "AMX", "flags": [...],
                                     #  "flags_source": "cpuid", "cores": 2}
    isa_class({"avx2", "avx_vnni"})  # "AVX2+VNNI"

The instruction sets come from the CPU itself, not from /proc/cpuinfo's flags line (which under
qemu-user, in some containers and some VMs describes the host). On x86 they are read through the
CPUID instruction (a few bytes of machine code run through ctypes), with the OS's XCR0 register
(XGETBV) deciding whether the AVX, AVX-512 and AMX register states are enabled, as the kernel's
own ISA choice (GCC's __builtin_cpu_supports) and onnxruntime's MLAS do. Where that code cannot
run (a system that refuses executable memory), numpy's CPUID-based __cpu_features__ answers
(it knows neither AVX-VNNI nor AMX), and /proc/cpuinfo only after that. Other architectures have
their own reader in FEATURE_READERS (the hook for ARM's HWCAP); until one is registered there,
/proc/cpuinfo's "Features" line answers. The model name still comes from /proc/cpuinfo.

Every feature set uses Linux's /proc/cpuinfo flag names, so `isa_class` is a pure function of
a set of names and can be tested with any set. The classes, from the most capable down (the
first that holds wins):

    AMX                 amx_tile with amx_bf16 or amx_int8 (Sapphire Rapids and later)
    AVX-512+BF16/VNNI   avx512f with avx512_bf16 or avx512_vnni (Cascade/Cooper/Ice Lake, Zen 4)
    AVX-512             avx512f
    AVX2+VNNI           avx2 with avx_vnni (Alder Lake and later client cores)
    AVX2                avx2
    x86-64              any other x86 flag set
    <machine>           no x86 flags at all: platform.machine(), e.g. "aarch64"

On 64-bit ARM (aarch64), `cpu_info` reads the CPU's features from the kernel's HWCAP words
(getauxval(AT_HWCAP) and AT_HWCAP2, or /proc/self/auxv), not /proc/cpuinfo, which an emulator
such as qemu-user passes through from its host. `arm_class` names them: "ARMv8 NEON" (Advanced
SIMD, in every aarch64 CPU) followed by what it has of "+dotprod" (SDOT/UDOT, int8), "+i8mm"
(int8 matrix multiply), "+bf16" and "+SVE" or "+SVE2", e.g. "ARMv8 NEON" (Raspberry Pi 4,
Cortex-A72), "ARMv8 NEON+dotprod" (Raspberry Pi 5, Cortex-A76; Jetson Orin, Cortex-A78AE),
"ARMv8 NEON+dotprod+i8mm+bf16+SVE" (Graviton3, Neoverse V1).

Standard library only.
"""

from __future__ import annotations

import ctypes
import functools
import importlib
import mmap
import os
import platform
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from .protocols import StrPath

CPUINFO = Path("/proc/cpuinfo")
ISA_CLASSES = ("AMX", "AVX-512+BF16/VNNI", "AVX-512", "AVX2+VNNI", "AVX2", "x86-64")
BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # the flags of the CPUs that run bf16 natively (AMX, AVX-512 BF16)
X86_MACHINES = ("x86_64", "amd64", "x64")
# Keys of /proc/cpuinfo that hold the CPU's name, in order of preference (x86, then ARM and others).
_MODEL_KEYS = ("model name", "hardware", "processor", "cpu model", "cpu")
_X86_MARKERS = {"sse", "sse2", "lm", "cx8", "fpu"}  # flags every x86-64 CPU lists

# Linux's arm64 HWCAP bits (arch/arm64/include/uapi/asm/hwcap.h), named as /proc/cpuinfo names them.
AT_HWCAP, AT_HWCAP2 = 16, 26
ARM_HWCAP = {0: "fp", 1: "asimd", 3: "aes", 4: "pmull", 5: "sha1", 6: "sha2", 7: "crc32", 8: "atomics",
             9: "fphp", 10: "asimdhp", 12: "asimdrdm", 17: "sha3", 20: "asimddp", 21: "sha512", 22: "sve",
             23: "asimdfhm"}  # fmt: skip
ARM_HWCAP2 = {1: "sve2", 9: "svei8mm", 12: "svebf16", 13: "i8mm", 14: "bf16"}
# The suffixes of an ARM class, in order, and the HWCAP names that give each.
_ARM_EXTENSIONS = (("+dotprod", ("asimddp",)), ("+i8mm", ("i8mm",)), ("+bf16", ("bf16",)))

# CPUID bits, by Linux's flag names: (leaf, subleaf, register index in EAX, EBX, ECX, EDX, bit).
CPUID_BITS: dict[str, tuple[int, int, int, int]] = {
    "fpu": (1, 0, 3, 0),
    "cx8": (1, 0, 3, 8),
    "cmov": (1, 0, 3, 15),
    "mmx": (1, 0, 3, 23),
    "fxsr": (1, 0, 3, 24),
    "sse": (1, 0, 3, 25),
    "sse2": (1, 0, 3, 26),
    "pni": (1, 0, 2, 0),
    "pclmulqdq": (1, 0, 2, 1),
    "ssse3": (1, 0, 2, 9),
    "fma": (1, 0, 2, 12),
    "cx16": (1, 0, 2, 13),
    "sse4_1": (1, 0, 2, 19),
    "sse4_2": (1, 0, 2, 20),
    "movbe": (1, 0, 2, 22),
    "popcnt": (1, 0, 2, 23),
    "aes": (1, 0, 2, 25),
    "xsave": (1, 0, 2, 26),
    "osxsave": (1, 0, 2, 27),
    "avx": (1, 0, 2, 28),
    "f16c": (1, 0, 2, 29),
    "bmi1": (7, 0, 1, 3),
    "avx2": (7, 0, 1, 5),
    "bmi2": (7, 0, 1, 8),
    "avx512f": (7, 0, 1, 16),
    "avx512dq": (7, 0, 1, 17),
    "avx512ifma": (7, 0, 1, 21),
    "avx512cd": (7, 0, 1, 28),
    "sha_ni": (7, 0, 1, 29),
    "avx512bw": (7, 0, 1, 30),
    "avx512vl": (7, 0, 1, 31),
    "avx512vbmi": (7, 0, 2, 1),
    "avx512_vbmi2": (7, 0, 2, 6),
    "gfni": (7, 0, 2, 8),
    "vaes": (7, 0, 2, 9),
    "vpclmulqdq": (7, 0, 2, 10),
    "avx512_vnni": (7, 0, 2, 11),
    "avx512_bitalg": (7, 0, 2, 12),
    "avx512_vpopcntdq": (7, 0, 2, 14),
    "avx512_vp2intersect": (7, 0, 3, 8),
    "amx_bf16": (7, 0, 3, 22),
    "avx512_fp16": (7, 0, 3, 23),
    "amx_tile": (7, 0, 3, 24),
    "amx_int8": (7, 0, 3, 25),
    "avx_vnni": (7, 1, 0, 4),
    "avx512_bf16": (7, 1, 0, 5),
    "lahf_lm": (0x80000001, 0, 2, 0),
    "abm": (0x80000001, 0, 2, 5),
    "sse4a": (0x80000001, 0, 2, 6),
    "lm": (0x80000001, 0, 3, 29),
}
# Features that need a register state the OS enables in XCR0: YMM (bits 1-2), ZMM (5-7), AMX tiles (17-18).
_XCR0_YMM, _XCR0_ZMM, _XCR0_TILE = 0x6, 0xE6, 0x60000
_NEEDS_YMM = ("avx", "fma", "f16c", "vaes", "vpclmulqdq")
# numpy's __cpu_features__ names (its CPUID reader; no AVX-VNNI, no AMX) -> Linux's.
_NUMPY_NAMES = {
    "SSE": "sse", "SSE2": "sse2", "SSE3": "pni", "SSSE3": "ssse3", "SSE41": "sse4_1", "SSE42": "sse4_2",
    "POPCNT": "popcnt", "AVX": "avx", "F16C": "f16c", "FMA3": "fma", "AVX2": "avx2", "MOVBE": "movbe",
    "BMI": "bmi1", "BMI2": "bmi2", "LZCNT": "abm", "CX16": "cx16", "LAHF": "lahf_lm", "GFNI": "gfni",
    "VAES": "vaes", "VPCLMULQDQ": "vpclmulqdq", "AVX512F": "avx512f", "AVX512CD": "avx512cd",
    "AVX512VL": "avx512vl", "AVX512BW": "avx512bw", "AVX512DQ": "avx512dq", "AVX512IFMA": "avx512ifma",
    "AVX512VBMI": "avx512vbmi", "AVX512VBMI2": "avx512_vbmi2", "AVX512BITALG": "avx512_bitalg",
    "AVX512VPOPCNTDQ": "avx512_vpopcntdq", "AVX512VNNI": "avx512_vnni", "AVX512BF16": "avx512_bf16",
    "AVX512FP16": "avx512_fp16",
}  # fmt: skip

# System V x86-64: void cpuid(uint32 leaf, uint32 subleaf, uint32 out[4]) -> out = EAX, EBX, ECX, EDX.
_CPUID_CODE = bytes.fromhex(
    "53"  # push rbx (callee-saved, CPUID writes it)
    "4989d0"  # mov r8, rdx (out)
    "89f8"  # mov eax, edi (leaf)
    "89f1"  # mov ecx, esi (subleaf)
    "0fa2"  # cpuid
    "418900"  # mov [r8], eax
    "41895804"  # mov [r8+4], ebx
    "41894808"  # mov [r8+8], ecx
    "4189500c"  # mov [r8+12], edx
    "5b"  # pop rbx
    "c3"  # ret
)
# uint64 xgetbv(uint32 xcr): EDX:EAX of XGETBV (only valid where CPUID reports osxsave).
_XGETBV_CODE = bytes.fromhex("89f90f01d048c1e2204809d0c3")  # mov ecx,edi; xgetbv; shl rdx,32; or rax,rdx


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


def arm_class(features: Iterable[str]) -> str:
    """The ARM class of a set of aarch64 feature names (HWCAP's, as /proc/cpuinfo spells them).

    "ARMv8 NEON" plus "+dotprod", "+i8mm", "+bf16" and then "+SVE2" or "+SVE" where present;
    "aarch64" when there is no Advanced SIMD ("asimd") at all.
    """
    f = {str(x).strip().lower() for x in features}
    if "asimd" not in f:
        return "aarch64"
    name = "ARMv8 NEON" + "".join(suffix for suffix, names in _ARM_EXTENSIONS if f.intersection(names))
    return name + ("+SVE2" if "sve2" in f else "+SVE" if "sve" in f else "")


def hwcap_features(hwcap: int, hwcap2: int = 0) -> set[str]:
    """The feature names of aarch64 HWCAP and HWCAP2 words (only the bits ARM_HWCAP/ARM_HWCAP2 name)."""
    names = {n for bit, n in ARM_HWCAP.items() if hwcap >> bit & 1}
    return names | {n for bit, n in ARM_HWCAP2.items() if hwcap2 >> bit & 1}


def read_hwcaps(auxv: StrPath = Path("/proc/self/auxv")) -> tuple[int, int]:
    """(AT_HWCAP, AT_HWCAP2) of this process: getauxval from the C library, else the auxiliary
    vector file (pairs of native unsigned longs); (0, 0) where neither answers."""
    import ctypes
    import struct

    try:
        getauxval = ctypes.CDLL(None).getauxval
        getauxval.restype, getauxval.argtypes = ctypes.c_ulong, [ctypes.c_ulong]
        return int(getauxval(AT_HWCAP)), int(getauxval(AT_HWCAP2))
    except (AttributeError, OSError):
        pass
    try:
        data = Path(auxv).read_bytes()
    except OSError:
        return 0, 0
    words = struct.unpack(f"{len(data) // 8}Q", data[: len(data) // 8 * 8])
    pairs = dict(zip(words[0::2], words[1::2]))
    return pairs.get(AT_HWCAP, 0), pairs.get(AT_HWCAP2, 0)


def is_aarch64(machine: str | None = None) -> bool:
    """Whether `machine` (default platform.machine()) is 64-bit ARM."""
    return (machine or platform.machine()).lower() in ("aarch64", "arm64")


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


def flags_of_cpuid(cpuid: Callable[[int, int], tuple[int, int, int, int]], xcr0: int | None) -> set[str]:
    """The Linux flag names of a CPU, from its CPUID answers and its XCR0 register.

    cpuid(leaf, subleaf) -> (EAX, EBX, ECX, EDX); xcr0: XGETBV(0), or None where the OS has not
    enabled XSAVE (then no AVX feature is usable). A feature whose register state the OS does not
    enable (YMM for AVX*, ZMM for AVX-512, tiles for AMX) is left out, as Linux leaves it out.
    """
    max_basic = cpuid(0, 0)[0]
    max_ext = cpuid(0x80000000, 0)[0]
    regs: dict[tuple[int, int], tuple[int, int, int, int]] = {}
    for leaf, sub in {(b[0], b[1]) for b in CPUID_BITS.values()}:
        supported = leaf <= max_ext if leaf >= 0x80000000 else leaf <= max_basic
        if supported and sub > 0:
            supported = max_basic >= 7 and cpuid(7, 0)[0] >= sub  # leaf 7's EAX: its highest subleaf
        regs[leaf, sub] = cpuid(leaf, sub) if supported else (0, 0, 0, 0)
    flags = {name for name, (leaf, sub, r, bit) in CPUID_BITS.items() if regs[leaf, sub][r] >> bit & 1}
    x = xcr0 if "osxsave" in flags and xcr0 is not None else 0
    if x & _XCR0_YMM != _XCR0_YMM:
        flags -= {f for f in flags if f.startswith(("avx", "amx")) or f in _NEEDS_YMM}
    if x & _XCR0_ZMM != _XCR0_ZMM:
        flags -= {f for f in flags if f.startswith("avx512")}
    if x & _XCR0_TILE != _XCR0_TILE:
        flags -= {f for f in flags if f.startswith("amx")}
    return flags


def _machine_code(code: bytes, restype: Any, *argtypes: Any) -> Any:
    """A ctypes function of x86-64 machine code in an executable anonymous mapping (kept alive by
    the function object)."""
    buf = mmap.mmap(-1, mmap.PAGESIZE, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    buf.write(code)
    fn = ctypes.CFUNCTYPE(restype, *argtypes)(ctypes.addressof(ctypes.c_char.from_buffer(buf)))
    fn._buf = buf  # type: ignore[attr-defined]
    return fn


def cpuid_flags() -> set[str]:
    """This x86-64 CPU's flags, read through CPUID and XGETBV (raises OSError or ValueError where
    executable memory is refused; call it only on x86-64)."""
    raw = _machine_code(_CPUID_CODE, None, ctypes.c_uint32, ctypes.c_uint32, ctypes.POINTER(ctypes.c_uint32))
    xgetbv = _machine_code(_XGETBV_CODE, ctypes.c_uint64, ctypes.c_uint32)

    def cpuid(leaf: int, sub: int) -> tuple[int, int, int, int]:
        out = (ctypes.c_uint32 * 4)()
        raw(leaf, sub, out)
        return out[0], out[1], out[2], out[3]

    osxsave = cpuid(1, 0)[2] >> 27 & 1
    return flags_of_cpuid(cpuid, int(xgetbv(0)) if osxsave else None)


def numpy_flags() -> set[str] | None:
    """This x86 CPU's flags from numpy's CPUID reader (__cpu_features__; None where numpy lacks it)."""
    for module in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):  # numpy >= 2, numpy 1.x
        try:
            features: dict[str, bool] = importlib.import_module(module).__cpu_features__
            break
        except (ImportError, AttributeError):
            continue
    else:
        return None
    flags = {_NUMPY_NAMES[k] for k, on in features.items() if on and k in _NUMPY_NAMES}
    return flags | {"fpu", "lm"} if flags else None  # every CPU numpy's x86-64 build runs on has both


def proc_cpuinfo_flags(path: StrPath | None = None) -> set[str]:
    """The flags (x86) or Features (ARM) line of /proc/cpuinfo (path: CPUINFO by default; empty where
    it does not exist)."""
    try:
        return parse_cpuinfo(Path(path or CPUINFO).read_text())[1]
    except OSError:
        return set()


def _x86_features() -> tuple[str, set[str]]:
    if platform.machine().lower() not in X86_MACHINES:  # asked of x86 on another CPU: never run x86 code here
        return "/proc/cpuinfo", proc_cpuinfo_flags()
    try:
        return "cpuid", cpuid_flags()
    except (OSError, ValueError, TypeError, AttributeError):
        pass
    flags = numpy_flags()
    return ("numpy", flags) if flags is not None else ("/proc/cpuinfo", proc_cpuinfo_flags())


def _arm_features() -> tuple[str, set[str]]:
    return "hwcap", hwcap_features(*read_hwcaps())  # not /proc/cpuinfo: an emulator passes its host's through


# The reader of each architecture's features, by platform.machine().lower(): () -> (source, flag names).
FEATURE_READERS: dict[str, Callable[[], tuple[str, set[str]]]] = {
    **dict.fromkeys(X86_MACHINES, _x86_features),
    "aarch64": _arm_features,
    "arm64": _arm_features,
}


@functools.cache
def cpu_features(machine: str | None = None) -> tuple[str, frozenset[str]]:
    """(source, flag names) of this CPU: the reader FEATURE_READERS has for its architecture
    (machine: platform.machine() by default), else /proc/cpuinfo's flags or Features line.
    source is "cpuid", "numpy" or "/proc/cpuinfo" (or what a registered reader says)."""
    arch = (machine or platform.machine()).lower()
    reader = FEATURE_READERS.get(arch)
    source, flags = reader() if reader else ("/proc/cpuinfo", proc_cpuinfo_flags())
    return source, frozenset(flags)


def cpu_flags() -> set[str]:
    """This CPU's flag names (cpu_features: CPUID on x86): the one answer the ISA class, bf16_support()
    and the benchmarks read."""
    return set(cpu_features()[1])


def cpu_model(path: StrPath | None = None) -> str:
    """The CPU's model name from `path` (CPUINFO by default); platform.processor() or machine() where it has none."""
    try:
        model = parse_cpuinfo(Path(path or CPUINFO).read_text())[0]
    except OSError:
        model = None
    return model or platform.processor() or platform.machine() or "unknown"


def cpu_info(path: StrPath | None = None, machine: str | None = None) -> dict[str, Any]:
    """{"model": name (from `path`, CPUINFO by default), "isa_class": the class of the flags (isa_class on x86,
    arm_class on aarch64), "flags": sorted flags, "flags_source": where the flags came from (cpu_features:
    CPUID on x86, HWCAP on aarch64), "cores": CPUs this process may use}. machine: platform.machine() by default."""
    source, flags = cpu_features(machine)
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return {
        "model": cpu_model(path),
        "isa_class": arm_class(flags) if is_aarch64(machine) else isa_class(flags),
        "flags": sorted(flags),
        "flags_source": source,
        "cores": cores,
    }
