"""Benchmarks of Sparse4D-edge: `benchmarks.fps` (the whole pipeline, frame by frame) and
`benchmarks.dfa` (the deformable aggregation op alone).

The machines these run on are shared and noisy, so every comparison is made inside one
process with the contenders interleaved, and what is reported (and checked against a
target) is a RATIO measured in that run: the median over iterations of the paired ratio
t_other / t_ours, where both timings of a pair come from the same iteration. Absolute
milliseconds are printed too, as context, never as a target.

This module holds what both benchmarks share: summary statistics, paired ratios, memory
readings, the environment record and the plain-text table.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from dataclasses import dataclass

import numpy as np


def summarize(seconds) -> dict:
    """Latency samples (seconds) -> median_ms, p90_ms, mean_ms, min_ms, max_ms, n, samples_ms.

    Percentiles interpolate linearly between samples (numpy's default). No samples: the
    statistics are None and n is 0.
    """
    ms = [1e3 * float(s) for s in seconds]
    if not ms:
        return {
            "median_ms": None,
            "p90_ms": None,
            "mean_ms": None,
            "min_ms": None,
            "max_ms": None,
            "n": 0,
            "samples_ms": [],
        }
    a = np.asarray(ms)
    return {
        "median_ms": float(np.median(a)),
        "p90_ms": float(np.percentile(a, 90)),
        "mean_ms": float(a.mean()),
        "min_ms": float(a.min()),
        "max_ms": float(a.max()),
        "n": len(ms),
        "samples_ms": [round(v, 4) for v in ms],
    }


def speedup(slow, fast) -> dict:
    """How many times faster `fast` is than `slow`, from paired samples (same iterations).

    slow, fast: equal-length sequences of seconds (pair i measured in iteration i).
    Returns paired_median (median of slow_i / fast_i, the number the targets use),
    ratio_of_medians and n. Without pairs both are None.
    """
    if len(slow) != len(fast):
        raise ValueError(f"speedup: expected paired samples of equal length, got {len(slow)} and {len(fast)}")
    pairs = [(float(s), float(f)) for s, f in zip(slow, fast) if f > 0]
    if not pairs:
        return {"paired_median": None, "ratio_of_medians": None, "n": 0}
    s, f = np.array(pairs).T
    return {
        "paired_median": float(np.median(s / f)),
        "ratio_of_medians": float(np.median(s) / np.median(f)),
        "n": len(pairs),
    }


def contender_list(text: str, choices, required: str | None = None) -> tuple[str, ...]:
    """A --contenders value: a comma list of names from `choices` (which must include `required`)."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in choices]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected a comma list of {list(choices)}, got {text!r}")
    if required is not None and required not in names:
        raise argparse.ArgumentTypeError(f"the contenders must include {required} (every ratio is against it)")
    return names


@dataclass(frozen=True)
class Target:
    """One goal of a benchmark: `value` compared with `threshold` (op ">=" or "<=")."""

    name: str
    value: float | None
    threshold: float
    op: str
    unit: str = "x"

    @property
    def passed(self) -> bool | None:
        if self.value is None or not math.isfinite(self.value):
            return None
        return self.value >= self.threshold if self.op == ">=" else self.value <= self.threshold

    @property
    def verdict(self) -> str:
        return {True: "PASS", False: "MISS", None: "n/a"}[self.passed]

    def line(self) -> str:
        got = "n/a" if self.value is None else f"{self.value:.3g}{self.unit}"
        return f"  [{self.verdict}] {self.name}: {got} (target {self.op} {self.threshold:g}{self.unit})"

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "value": self.value,
            "threshold": self.threshold,
            "op": self.op,
            "unit": self.unit,
            "passed": self.passed,
            "verdict": self.verdict,
        }


class CpuMeter:
    """How busy the machine was between start() and stop(), from /proc/stat (Linux).

    stop() returns wall_s, machine_cpus (CPUs kept busy by everything, steal included),
    self_cpus (by this process: os.times user + system) and others_cpus (the rest: other
    processes and the hypervisor). On a machine shared with other jobs, others_cpus > 0
    means the timings of the interval were taken on a partly occupied CPU. Elsewhere the
    machine readings are None.
    """

    BUSY_FIELDS = (0, 1, 2, 5, 6, 7)  # user nice system (idle iowait) irq softirq steal

    def __init__(self):
        self.start()

    @classmethod
    def _machine_busy_s(cls) -> float | None:
        try:
            with open("/proc/stat") as f:
                values = [int(v) for v in f.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        return sum(values[i] for i in cls.BUSY_FIELDS if i < len(values)) / os.sysconf("SC_CLK_TCK")

    @staticmethod
    def _self_s() -> float:
        t = os.times()
        return t.user + t.system

    def start(self) -> None:
        self._t0, self._m0, self._s0 = time.perf_counter(), self._machine_busy_s(), self._self_s()

    def stop(self) -> dict:
        wall = time.perf_counter() - self._t0
        m1 = self._machine_busy_s()
        self_cpus = (self._self_s() - self._s0) / wall
        machine = None if m1 is None or self._m0 is None else (m1 - self._m0) / wall
        others = None if machine is None else max(0.0, machine - self_cpus)
        return {
            "wall_s": wall,
            "machine_cpus": machine,
            "self_cpus": self_cpus,
            "others_cpus": others,
            "logical_cpus": os.cpu_count(),
        }


def contention_note(meter: dict, what: str) -> str:
    """One line on how busy the machine was; a warning when others used over a quarter CPU."""
    if meter["others_cpus"] is None:
        return f"(machine load during {what} not available on this platform)"
    line = (
        f"other processes kept {meter['others_cpus']:.2f} of {meter['logical_cpus']} CPUs busy during {what} "
        f"(this process {meter['self_cpus']:.2f})"
    )
    if meter["others_cpus"] > 0.25:
        line = (
            "WARNING: " + line + ". The machine was shared: absolute times are inflated, and so are ratios "
            "against work made of many short multi-threaded ops (torch eager), which wait for a descheduled thread."
        )
    return line


def rss_mb() -> float:
    """Resident set size of this process now, MiB (VmRSS of /proc/self/status; ru_maxrss elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return max_rss_mb()


def max_rss_mb() -> float:
    """Peak resident set size of this process so far, MiB (runtime.environment.peak_rss_mb; 0 where the platform does not say)."""
    from runtime.environment import peak_rss_mb

    return peak_rss_mb() or 0.0


def cpu_line(env: dict) -> str:
    """ "CPU: <model>, ISA class <class>, <n> thread(s)": the line every benchmark prints beside its figures
    (figures of one ISA class are never quoted as another's)."""
    return f"CPU: {env['cpu_model']}, ISA class {env['isa_class']}, {env['threads']} thread(s)"


def _version(module: str) -> str | None:
    try:
        mod = __import__(module)
    except ImportError:
        return None
    return str(getattr(mod, "__version__", "unknown"))


def environment(threads: int) -> dict:
    """Where and with what a benchmark ran: CPU, thread count, interpreter and library versions."""
    from runtime.cpuinfo import cpu_info

    cpu = cpu_info()
    return {
        "cpu_model": cpu["model"],
        "isa_class": cpu["isa_class"],
        "cpu_flags": sorted(f for f in cpu["flags"] if f.startswith(("avx", "amx", "fma", "f16c"))),
        "date": time.strftime("%Y-%m-%d"),
        "logical_cpus": os.cpu_count(),
        "threads": threads,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": {
            name: _version(module)
            for name, module in (
                ("torch", "torch"),
                ("onnxruntime", "onnxruntime"),
                ("numpy", "numpy"),
                ("opencv", "cv2"),
                ("onnx", "onnx"),
            )
        },
    }


def table(headers, rows) -> str:
    """A plain-text table: the first column left-aligned, the others right-aligned."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]

    def fmt(r):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([fmt(cells[0]), rule] + [fmt(r) for r in cells[1:]])


def ms(value) -> str:
    """A latency in ms for a table cell ('-' when there is none)."""
    if value is None:
        return "-"
    return f"{value:.0f}" if value >= 100 else f"{value:.1f}" if value >= 1 else f"{value:.3f}"


def times(value) -> str:
    """A ratio for a table cell ('-' when there is none)."""
    return "-" if value is None else f"{value:.2f}x"
