"""Benchmark vo-synth: frames/s of the full render (both cameras + depth + PNG writing).

Usage: python tools/bench_synth.py [--frames 100] [--width 416] [--height 128]

Prints the world-building time and the frames/s of rendering plus writing, measured by rendering
a fresh sequence into a temporary folder. The cores may be shared with other work: the number is
what this machine gave at that moment.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from vo.data.synth.materials import texture_library
from vo.data.synth.writer import make_params, write_sequence


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100, help="frames to render (default 100)")
    p.add_argument("--width", type=int, default=416, help="image width (default 416)")
    p.add_argument("--height", type=int, default=128, help="image height (default 128)")
    p.add_argument("--seq", default="00", help="sequence id (default 00)")
    p.add_argument("--moving-object", action="store_true", help="include the moving car")
    args = p.parse_args()
    t0 = time.perf_counter()
    texture_library()
    t_textures = time.perf_counter() - t0
    params = make_params(args.seq, frames=args.frames, width=args.width, height=args.height,
                         moving_object=args.moving_object)
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        write_sequence(tmp, params, progress=False)
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
    load = os.getloadavg()[0]
    print(f"textures (once per process): {t_textures:.2f} s")
    print(f"{args.frames} frames at {args.width}x{args.height} (2 cameras + left depth, PNG): {total:.2f} s "
          f"including world building -> {args.frames / total:.1f} frames/s (load average {load:.2f}, {os.cpu_count()} cores)")
    print(f"CPU time (all threads): {1000 * cpu / args.frames:.1f} ms per frame")


if __name__ == "__main__":
    main()
