"""runtime.cpuinfo: the ISA class is a pure function of the flag set; the flags come from CPUID (XCR0
deciding which register states the OS enables), never from /proc/cpuinfo's flags line, which only
names the model; each architecture has its reader (the hook ARM's HWCAP reader fills)."""

from __future__ import annotations

import platform

import pytest

import runtime.cpuinfo as cpuinfo
from runtime.cpuinfo import (
    CPUID_BITS,
    ISA_CLASSES,
    arm_class,
    cpu_flags,
    cpu_info,
    cpu_model,
    flags_of_cpuid,
    hwcap_features,
    is_aarch64,
    isa_class,
    parse_cpuinfo,
    read_hwcaps,
)

X86 = platform.machine().lower() in ("x86_64", "amd64")

HASWELL = {"fpu", "sse", "sse2", "ssse3", "sse4_1", "sse4_2", "avx", "avx2", "fma", "lm"}
ALDER_LAKE = HASWELL | {"avx_vnni"}
SKYLAKE_SP = HASWELL | {"avx512f", "avx512dq", "avx512cd", "avx512bw", "avx512vl"}
CASCADE_LAKE = SKYLAKE_SP | {"avx512_vnni"}
COOPER_LAKE = CASCADE_LAKE | {"avx512_bf16"}
SAPPHIRE_RAPIDS = COOPER_LAKE | {"avx_vnni", "amx_tile", "amx_bf16", "amx_int8", "avx512_fp16"}
WESTMERE = {"fpu", "sse", "sse2", "ssse3", "sse4_1", "sse4_2", "lm"}
ARM = {"fp", "asimd", "evtstrm", "aes", "pmull", "sha1", "sha2", "crc32", "atomics"}


@pytest.mark.parametrize(
    "flags, expected",
    [
        (HASWELL, "AVX2"),
        (ALDER_LAKE, "AVX2+VNNI"),
        (SKYLAKE_SP, "AVX-512"),
        (CASCADE_LAKE, "AVX-512+BF16/VNNI"),
        (COOPER_LAKE, "AVX-512+BF16/VNNI"),
        (SKYLAKE_SP | {"avx512_bf16"}, "AVX-512+BF16/VNNI"),
        (SAPPHIRE_RAPIDS, "AMX"),
        (SAPPHIRE_RAPIDS - {"amx_bf16"}, "AMX"),  # amx_int8 alone is enough
        (SAPPHIRE_RAPIDS - {"amx_bf16", "amx_int8"}, "AVX-512+BF16/VNNI"),  # a tile unit without a compute unit
        (WESTMERE, "x86-64"),
    ],
)
def test_isa_class_of_each_cpu_generation(flags, expected):
    assert isa_class(flags) == expected
    assert isa_class(sorted(flags)) == expected  # any iterable of names
    assert isa_class({f.upper() for f in flags}) == expected  # case does not matter


def test_isa_class_without_x86_flags_is_the_machine():
    assert isa_class(ARM, machine="aarch64") == "aarch64"
    assert isa_class(set(), machine="riscv64") == "riscv64"


def test_avx_vnni_without_avx2_is_not_avx2():
    assert isa_class(WESTMERE | {"avx", "avx_vnni"}) == "x86-64"


X86_TEXT = """processor\t: 0
vendor_id\t: GenuineIntel
model\t\t: 143
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse sse2 lm avx avx2 avx512f avx512_vnni avx512_bf16 amx_tile amx_bf16

processor\t: 1
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse sse2 lm avx avx2 avx512f avx512_vnni avx512_bf16 amx_tile amx_bf16
"""

ARM_TEXT = """processor\t: 0
BogoMIPS\t: 50.00
Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics
CPU implementer\t: 0x41
CPU part\t: 0xd0c

"""


def test_parse_cpuinfo_reads_the_model_name_and_the_flags():
    model, flags = parse_cpuinfo(X86_TEXT)
    assert model == "Intel(R) Xeon(R) Platinum 8480+"
    assert flags == {
        "fpu",
        "sse",
        "sse2",
        "lm",
        "avx",
        "avx2",
        "avx512f",
        "avx512_vnni",
        "avx512_bf16",
        "amx_tile",
        "amx_bf16",
    }
    assert isa_class(flags) == "AMX"


def test_parse_cpuinfo_reads_arm_features_and_no_numeric_model():
    model, flags = parse_cpuinfo(ARM_TEXT)
    assert model is None  # "processor: 0" is a number, not a name
    assert flags == ARM


def test_cpu_info_takes_the_model_name_from_cpuinfo_and_the_flags_from_the_cpu(tmp_path):
    """A /proc/cpuinfo that claims AMX (as the host's does under qemu-user) names the model, nothing more."""
    path = tmp_path / "cpuinfo"
    path.write_text(X86_TEXT)
    info = cpu_info(path)
    assert info["model"] == "Intel(R) Xeon(R) Platinum 8480+"
    klass = arm_class if is_aarch64() else isa_class  # under qemu-aarch64 too: the flags are HWCAP's
    assert info["flags"] == sorted(cpu_flags()) and info["isa_class"] == klass(cpu_flags())
    if X86 and "amx_tile" not in cpu_flags():
        assert info["isa_class"] != "AMX"
    assert isinstance(info["cores"], int) and info["cores"] >= 1


def test_cpu_info_of_this_machine():
    info = cpu_info()
    assert set(info) == {"model", "isa_class", "flags", "flags_source", "cores"}
    assert info["model"] and isinstance(info["model"], str)
    assert info["isa_class"] == (arm_class if is_aarch64() else isa_class)(info["flags"])
    if X86:
        assert info["isa_class"] in ISA_CLASSES
        assert info["flags_source"] in ("cpuid", "numpy") and "sse2" in info["flags"]


def test_missing_cpuinfo_file_still_answers(tmp_path):
    info = cpu_info(tmp_path / "absent")
    assert info["model"] and info["flags"] == sorted(cpu_flags())


def test_cpu_model_reads_the_model_name_and_falls_back_to_the_platform(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text(X86_TEXT)
    assert cpu_model(path) == "Intel(R) Xeon(R) Platinum 8480+"
    assert cpu_model(tmp_path / "absent") == (platform.processor() or platform.machine() or "unknown")


# aarch64 HWCAP words of real cores (Linux's bits): a Cortex-A72 (Raspberry Pi 4), a Cortex-A76
# (Raspberry Pi 5; a Cortex-A78AE of a Jetson Orin has the same classes' bits), a Neoverse V1
# (Graviton3) and a Neoverse N2.
A72 = (1 << 0) | (1 << 1) | (1 << 3) | (1 << 4) | (1 << 5) | (1 << 6) | (1 << 7)
A76 = A72 | (1 << 8) | (1 << 9) | (1 << 10) | (1 << 12) | (1 << 20)
V1 = A76 | (1 << 22) | (1 << 23), (1 << 13) | (1 << 14) | (1 << 9) | (1 << 12)
N2 = A76 | (1 << 22), (1 << 1) | (1 << 13) | (1 << 14)


@pytest.mark.parametrize(
    "hwcap, hwcap2, expected",
    [
        (A72, 0, "ARMv8 NEON"),
        (A76, 0, "ARMv8 NEON+dotprod"),
        (*V1, "ARMv8 NEON+dotprod+i8mm+bf16+SVE"),
        (*N2, "ARMv8 NEON+dotprod+i8mm+bf16+SVE2"),
        (A76 | (1 << 22), 0, "ARMv8 NEON+dotprod+SVE"),
        (A76, 1 << 13, "ARMv8 NEON+dotprod+i8mm"),
        (1 << 0, 0, "aarch64"),  # no Advanced SIMD
    ],
)
def test_arm_class_of_hwcap_words(hwcap, hwcap2, expected):
    assert arm_class(hwcap_features(hwcap, hwcap2)) == expected


def test_hwcap_features_are_cpuinfo_names():
    assert hwcap_features(A76) == {"fp", "asimd", "aes", "pmull", "sha1", "sha2", "crc32", "atomics", "fphp",
                                   "asimdhp", "asimdrdm", "asimddp"}  # fmt: skip
    assert arm_class(ARM) == "ARMv8 NEON"  # /proc/cpuinfo's spelling is accepted too
    assert arm_class({"ASIMD", "ASIMDDP"}) == "ARMv8 NEON+dotprod"


def test_read_hwcaps_from_an_auxv_file(tmp_path, monkeypatch):
    import ctypes
    import struct

    auxv = tmp_path / "auxv"
    auxv.write_bytes(struct.pack("8Q", 6, 4096, 16, A76, 26, 1 << 13, 0, 0))  # AT_PAGESZ, AT_HWCAP, AT_HWCAP2, AT_NULL

    class NoGetauxval:  # a C library without getauxval: the file is read instead
        def __init__(self, name):
            pass

    monkeypatch.setattr(ctypes, "CDLL", NoGetauxval)
    assert read_hwcaps(auxv) == (A76, 1 << 13)
    assert read_hwcaps(tmp_path / "absent") == (0, 0)


def test_cpu_info_on_aarch64_reads_hwcap_not_cpuinfo(tmp_path, monkeypatch):
    """Under qemu-user /proc/cpuinfo is the x86 host's: the ARM class must come from HWCAP."""
    path = tmp_path / "cpuinfo"
    path.write_text(X86_TEXT)
    monkeypatch.setattr(cpuinfo, "read_hwcaps", lambda: (A76, 0))
    cpuinfo.cpu_features.cache_clear()
    try:
        info = cpu_info(path, machine="aarch64")
    finally:
        cpuinfo.cpu_features.cache_clear()
    assert info["isa_class"] == "ARMv8 NEON+dotprod"
    assert "asimddp" in info["flags"] and "avx2" not in info["flags"]


@pytest.mark.skipif(not X86, reason=f"CPUID is x86's; this is {platform.machine()}")
def test_cpuid_agrees_with_numpys_own_cpuid_reader_on_every_name_numpy_knows():
    ours = cpuinfo.cpuid_flags()
    theirs = cpuinfo.numpy_flags()
    if theirs is None:
        pytest.skip("this numpy has no __cpu_features__")
    known = set(cpuinfo._NUMPY_NAMES.values())
    assert ours & known == theirs & known
    assert {"fpu", "sse", "sse2", "lm"} <= ours


# -- flags_of_cpuid: fake CPUID answers ----------------------------------------------------------------

YMM_ZMM_TILE = 0x7 | 0xE0 | 0x60000  # XCR0 of an OS that enables x87/SSE, AVX, AVX-512 and AMX state


def fake_cpuid(flags: set[str], max_basic: int = 0xD, leaf7_subleaves: int = 1):
    """cpuid(leaf, subleaf) of a CPU with exactly these CPUID_BITS flags (and osxsave)."""
    regs: dict[tuple[int, int], list[int]] = {}
    for name in flags | {"osxsave"}:
        leaf, sub, r, bit = CPUID_BITS[name]
        regs.setdefault((leaf, sub), [0, 0, 0, 0])[r] |= 1 << bit

    def cpuid(leaf: int, sub: int) -> tuple[int, int, int, int]:
        if leaf == 0:
            return (max_basic, 0, 0, 0)
        if leaf == 0x80000000:
            return (0x80000008, 0, 0, 0)
        out = list(regs.get((leaf, sub), [0, 0, 0, 0]))
        if (leaf, sub) == (7, 0):
            out[0] = leaf7_subleaves
        return (out[0], out[1], out[2], out[3])

    return cpuid


@pytest.mark.parametrize(
    "flags, expected",
    [
        (HASWELL, "AVX2"),
        (ALDER_LAKE, "AVX2+VNNI"),
        (SKYLAKE_SP, "AVX-512"),
        (COOPER_LAKE, "AVX-512+BF16/VNNI"),
        (SAPPHIRE_RAPIDS, "AMX"),
        (WESTMERE, "x86-64"),
    ],
)
def test_flags_of_cpuid_give_each_generations_class(flags, expected):
    got = flags_of_cpuid(fake_cpuid(flags), YMM_ZMM_TILE)
    assert got == flags | {"osxsave"}
    assert isa_class(got) == expected


def test_a_feature_whose_register_state_the_os_does_not_enable_is_left_out():
    cpuid = fake_cpuid(SAPPHIRE_RAPIDS)
    no_tiles = flags_of_cpuid(cpuid, 0x7 | 0xE0)
    assert isa_class(no_tiles) == "AVX-512+BF16/VNNI" and not {f for f in no_tiles if f.startswith("amx")}
    no_zmm = flags_of_cpuid(cpuid, 0x7)
    assert isa_class(no_zmm) == "AVX2+VNNI" and not {f for f in no_zmm if f.startswith("avx512")}
    no_ymm = flags_of_cpuid(cpuid, 0x3)
    assert isa_class(no_ymm) == "x86-64" and not {"avx", "avx2", "fma", "f16c"} & no_ymm
    assert isa_class(flags_of_cpuid(cpuid, None)) == "x86-64"  # no XSAVE from the OS: no AVX at all


def test_leaves_the_cpu_does_not_have_are_not_read():
    assert isa_class(flags_of_cpuid(fake_cpuid(SAPPHIRE_RAPIDS, max_basic=6), YMM_ZMM_TILE)) == "x86-64"
    no_subleaf_1 = flags_of_cpuid(fake_cpuid(COOPER_LAKE | {"avx_vnni"}, leaf7_subleaves=0), YMM_ZMM_TILE)
    assert not {"avx512_bf16", "avx_vnni"} & no_subleaf_1
    assert isa_class(no_subleaf_1) == "AVX-512+BF16/VNNI"  # avx512_vnni (subleaf 0) still counts


# -- where the flags come from -------------------------------------------------------------------------


@pytest.fixture
def fresh_features():
    cpuinfo.cpu_features.cache_clear()
    yield
    cpuinfo.cpu_features.cache_clear()


@pytest.mark.skipif(not X86, reason=f"the x86 readers run only on x86; this is {platform.machine()}")
def test_x86_falls_back_to_numpy_then_to_proc_cpuinfo(fresh_features, monkeypatch, tmp_path):
    def refused():
        raise PermissionError("executable memory refused")

    monkeypatch.setattr(cpuinfo, "cpuid_flags", refused)
    monkeypatch.setattr(cpuinfo, "numpy_flags", lambda: {"sse2", "avx2"})
    assert cpuinfo.cpu_features("x86_64") == ("numpy", frozenset({"sse2", "avx2"}))
    cpuinfo.cpu_features.cache_clear()
    monkeypatch.setattr(cpuinfo, "numpy_flags", lambda: None)
    path = tmp_path / "cpuinfo"
    path.write_text(X86_TEXT)
    monkeypatch.setattr(cpuinfo, "CPUINFO", path)
    source, flags = cpuinfo.cpu_features("x86_64")
    assert source == "/proc/cpuinfo" and isa_class(flags) == "AMX"


def test_x86_code_is_never_run_on_another_cpu(fresh_features, monkeypatch, tmp_path):
    def must_not_run():
        raise AssertionError("CPUID machine code run on a CPU that is not x86")

    path = tmp_path / "cpuinfo"
    path.write_text(X86_TEXT)
    monkeypatch.setattr(cpuinfo, "CPUINFO", path)
    monkeypatch.setattr(cpuinfo, "cpuid_flags", must_not_run)
    monkeypatch.setattr(cpuinfo.platform, "machine", lambda: "aarch64")
    source, flags = cpuinfo.cpu_features("x86_64")  # x86's reader asked for on an ARM machine
    assert source == "/proc/cpuinfo" and "avx2" in flags


def test_each_architecture_has_its_reader(fresh_features, monkeypatch, tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text(ARM_TEXT)
    monkeypatch.setattr(cpuinfo, "CPUINFO", path)
    assert cpuinfo.cpu_features("riscv64") == ("/proc/cpuinfo", frozenset(ARM))  # no reader registered
    cpuinfo.cpu_features.cache_clear()
    monkeypatch.setattr(cpuinfo, "read_hwcaps", lambda: (1 | 2 | (1 << 20), 0))  # fp, asimd, asimddp
    assert cpuinfo.cpu_features("aarch64") == ("hwcap", frozenset({"fp", "asimd", "asimddp"}))
