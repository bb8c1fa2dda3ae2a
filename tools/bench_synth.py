"""Benchmark vo-synth: frames/s of the full render (both cameras + depth + PNG writing).

Usage: python tools/bench_synth.py [--frames 100] [--width 416] [--height 128] [--repeats 3]

Renders a fresh sequence into a temporary folder ``--repeats`` times and prints, per run, the
wall-clock frames/s (world building included), the CPU time per frame summed over all threads
(``resource.getrusage``: user + system), and the load average. The cores may be shared with other
work: wall-clock frames/s is what the machine gave at that moment; CPU ms per frame is the cost
itself (on 2 free cores, frames/s is bounded by about 2000 / CPU ms per frame).
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time

from vo.cpu_info import describe_cpu
from vo.data.synth.materials import texture_library
from vo.data.synth.writer import make_params, write_sequence


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100, help="frames to render (default 100)")
    p.add_argument("--width", type=int, default=416, help="image width (default 416)")
    p.add_argument("--height", type=int, default=128, help="image height (default 128)")
    p.add_argument("--seq", default="00", help="sequence id (default 00)")
    p.add_argument("--repeats", type=int, default=3, help="number of timed runs (default 3)")
    p.add_argument("--moving-object", action="store_true", help="include the moving car")
    args = p.parse_args()
    print(describe_cpu())
    t0 = time.perf_counter()
    texture_library()
    print(f"textures (once per process): {time.perf_counter() - t0:.2f} s")
    params = make_params(args.seq, frames=args.frames, width=args.width, height=args.height,
                         moving_object=args.moving_object)
    for run in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            load_before = os.getloadavg()[0]
            t0, c0 = time.perf_counter(), _cpu_s()
            write_sequence(tmp, params, progress=False)
            total, cpu = time.perf_counter() - t0, _cpu_s() - c0
        print(f"run {run + 1}: {args.frames} frames at {args.width}x{args.height} (2 cameras + left depth, PNG) in "
              f"{total:.2f} s including world building -> {args.frames / total:.1f} frames/s; CPU (all threads) "
              f"{1000 * cpu / args.frames:.1f} ms per frame; load average {load_before:.2f} -> "
              f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
