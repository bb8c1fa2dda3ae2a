"""vo.cpu_info: the CPU's model and AVX2 / AVX-512 / VNNI / FMA flags from /proc/cpuinfo text."""

from __future__ import annotations

from pathlib import Path

from vo.cpu_info import CpuInfo, describe_cpu, parse_cpuinfo, read_cpu_info

# Two processors of an AVX2-only AMD EPYC (abridged from this project's CI machine).
EPYC_AVX2 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse sse2 ssse3 fma sse4_1 sse4_2 avx f16c avx2 bmi2 sha_ni
bugs\t\t: sysret_ss_attrs

processor\t: 1
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse sse2 ssse3 fma sse4_1 sse4_2 avx f16c avx2 bmi2 sha_ni
"""

XEON_VNNI = """processor\t: 0
model name\t: Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz
flags\t\t: fpu sse2 fma avx avx2 avx512f avx512dq avx512bw avx512vl avx512_vnni avx512_bf16
"""

# Alder Lake: 256-bit VNNI without AVX-512.
ALDER_LAKE = """processor\t: 0
model name\t: 12th Gen Intel(R) Core(TM) i7-1260P
flags\t\t: fpu sse2 fma avx avx2 avx_vnni
"""

ARM = """processor\t: 0
BogoMIPS\t: 50.00
Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics asimddp
CPU implementer\t: 0x41
"""


def test_avx2_only_cpu() -> None:
    info = parse_cpuinfo(EPYC_AVX2)
    assert (info.model, info.cores) == ("AMD EPYC", 2)
    assert (info.avx2, info.avx512, info.vnni, info.fma) == (True, False, False, True)
    assert describe_cpu(info) == "CPU: AMD EPYC, 2 cores, AVX2 yes, AVX-512 no, VNNI no, FMA yes"
    assert info.to_dict()["flags_of_interest"] == ["avx2", "fma"]


def test_avx512_vnni_and_avx_vnni() -> None:
    xeon = parse_cpuinfo(XEON_VNNI)
    assert (xeon.avx2, xeon.avx512, xeon.vnni, xeon.fma) == (True, True, True, True)
    assert describe_cpu(xeon) == ("CPU: Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz, 1 core, AVX2 yes, "
                                  "AVX-512 yes, VNNI yes, FMA yes")
    assert xeon.to_dict()["flags_of_interest"] == ["avx2", "fma", "avx512f", "avx512_vnni"]
    alder = parse_cpuinfo(ALDER_LAKE)
    assert (alder.avx512, alder.vnni) == (False, True)


def test_arm_has_flags_but_none_of_these_and_no_model_is_unknown() -> None:
    info = parse_cpuinfo(ARM)
    assert info.model == "unknown" and info.flags is not None and "asimd" in info.flags
    assert (info.avx2, info.avx512, info.vnni, info.fma) == (False, False, False, False)


def test_unknown_flags_are_not_reported_as_absent(tmp_path: Path) -> None:
    info = parse_cpuinfo("processor : 0\nmodel name : Mystery CPU\n")
    assert info.flags is None and info.avx2 is None and info.vnni is None
    assert describe_cpu(info) == "CPU: Mystery CPU, 1 core, AVX2 unknown, AVX-512 unknown, VNNI unknown, FMA unknown"
    assert describe_cpu(CpuInfo("x", None, None)).startswith("CPU: x, ? cores, ")
    missing = read_cpu_info(tmp_path / "no_cpuinfo")  # e.g. macOS or Windows
    assert missing.flags is None and missing.model and missing.cores is not None and missing.cores >= 1


def test_read_cpu_info_reads_the_file_and_counts_usable_cores(tmp_path: Path) -> None:
    path = tmp_path / "cpuinfo"
    path.write_text(XEON_VNNI)
    info = read_cpu_info(path)
    assert info.model.startswith("Intel(R) Xeon(R)") and info.vnni is True
    assert info.cores is not None and info.cores >= 1  # this process's CPUs, not the file's one entry
