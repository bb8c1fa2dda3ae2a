"""The CPU's model name and the instruction sets that change this project's figures.

Benchmarks print :func:`describe_cpu`'s line because their numbers depend on it: onnxruntime's
int8 kernels differ between x86 CPUs with VNNI (``avx512_vnni`` or ``avx_vnni``: 8-bit dot products
into 32-bit sums) and those without (AVX2 only: pairs of products summed into 16 bits first), and
torch dispatches its kernels by AVX2 / AVX-512. Nothing is read at import; on Linux the flags come
from ``/proc/cpuinfo``, elsewhere they are unknown (and said so, never guessed as absent).
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path

CPUINFO_PATH = Path("/proc/cpuinfo")
#: Flags whose presence the benchmarks report (Linux's names).
FLAGS_OF_INTEREST = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni")
VNNI_FLAGS = frozenset({"avx512_vnni", "avx_vnni"})
#: ``/proc/cpuinfo`` keys of the model name (x86, then ARM's) and of the flag list (x86, ARM).
_MODEL_KEYS = ("model name", "Model", "Hardware")
_FLAG_KEYS = ("flags", "Features")


@dataclass(frozen=True)
class CpuInfo:
    """What is known of the CPU.

    Attributes:
        model: the model name (``unknown`` when nothing says).
        cores: logical CPUs (those this process may use, when read from the machine); None if unknown.
        flags: the CPU's feature flags (lower case, Linux's names), or None where they cannot be read.
    """

    model: str
    cores: int | None
    flags: frozenset[str] | None

    def has(self, *names: str) -> bool | None:
        """Whether any of the flags ``names`` is present; None when the flags are unknown."""
        return None if self.flags is None else any(name in self.flags for name in names)

    @property
    def avx2(self) -> bool | None:
        return self.has("avx2")

    @property
    def avx512(self) -> bool | None:
        """AVX-512 foundation (``avx512f``)."""
        return self.has("avx512f")

    @property
    def vnni(self) -> bool | None:
        """8-bit dot-product instructions, 512-bit (``avx512_vnni``) or 256-bit (``avx_vnni``)."""
        return self.has(*sorted(VNNI_FLAGS))

    @property
    def fma(self) -> bool | None:
        return self.has("fma")

    def to_dict(self) -> dict[str, object]:
        """JSON-ready summary: model, cores, the four yes/no answers and the flags of interest present."""
        present = None if self.flags is None else [f for f in FLAGS_OF_INTEREST if f in self.flags]
        return {"model": self.model, "cores": self.cores, "avx2": self.avx2, "avx512f": self.avx512,
                "vnni": self.vnni, "fma": self.fma, "flags_of_interest": present}


def _first_value(text: str, keys: tuple[str, ...]) -> str | None:
    """The value of the first ``key : value`` line of ``text`` whose key is the earliest of ``keys`` present."""
    values: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        key = key.strip()
        if sep and key in keys and key not in values:
            values[key] = value.strip()
    return next((values[k] for k in keys if k in values), None)


def parse_cpuinfo(text: str) -> CpuInfo:
    """:class:`CpuInfo` of a ``/proc/cpuinfo`` text; ``cores`` counts its ``processor`` entries.

    The model and flags are those of the first processor listed (all are alike on the machines
    this runs on). A text without a flags line gives ``flags=None`` (unknown), not an empty set.
    """
    model = _first_value(text, _MODEL_KEYS) or "unknown"
    flag_text = _first_value(text, _FLAG_KEYS)
    flags = None if flag_text is None else frozenset(flag_text.lower().split())
    processors = sum(1 for line in text.splitlines() if line.partition(":")[0].strip() == "processor")
    return CpuInfo(model=model, cores=processors or None, flags=flags)


def _usable_cores() -> int | None:
    """Logical CPUs this process may run on (its affinity where the OS has one, else all)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count()


def read_cpu_info(path: str | os.PathLike = CPUINFO_PATH) -> CpuInfo:
    """This machine's :class:`CpuInfo`: from ``path`` (Linux's ``/proc/cpuinfo``) when readable.

    Elsewhere (or if it is unreadable) the model is ``platform.processor()`` (or ``unknown``) and
    the flags are unknown. ``cores`` is always the number this process may use.
    """
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        info = CpuInfo(model=platform.processor() or "unknown", cores=None, flags=None)
    else:
        info = parse_cpuinfo(text)
    return CpuInfo(model=info.model, cores=_usable_cores() or info.cores, flags=info.flags)


def _yes_no(value: bool | None) -> str:
    return "unknown" if value is None else ("yes" if value else "no")


def describe_cpu(info: CpuInfo | None = None) -> str:
    """One line, e.g. ``CPU: AMD EPYC, 2 cores, AVX2 yes, AVX-512 no, VNNI no, FMA yes`` (this machine by default)."""
    info = read_cpu_info() if info is None else info
    cores = "? cores" if info.cores is None else f"{info.cores} core{'s' if info.cores != 1 else ''}"
    return (f"CPU: {info.model}, {cores}, AVX2 {_yes_no(info.avx2)}, AVX-512 {_yes_no(info.avx512)}, "
            f"VNNI {_yes_no(info.vnni)}, FMA {_yes_no(info.fma)}")
