"""Benchmark: DepthNet forward+backward on CPU with and without ATEN_CPU_CAPABILITY=avx2.

torch's CPU kernels (ELU among them) are dispatched by CPU capability; on AVX-512 machines the
AVX-512 ELU kernel has been measured several times slower than the AVX2 one. Each setting runs
in its own subprocess (the variable is read once, when torch loads). Prints seconds per
iteration for both and their ratio.

    .venv/bin/python tools/bench_elu_dispatch.py [--iterations 5] [--width 0.25] [--size 128 416]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from vo.cpu_info import describe_cpu

_CHILD = """
import json, sys, time, torch
from training.nets import DepthNet
torch.manual_seed(0)
width, h, w, n = float(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
torch.set_num_threads(int(sys.argv[5]))
net = DepthNet(width=width)
x = torch.randn(1, 3, h, w)
def step():
    net.zero_grad()
    sum(o.mean() for o in net(x)).backward()
step()
t0 = time.perf_counter()
for _ in range(n):
    step()
elu_x = torch.randn(1 << 22)
t1 = time.perf_counter()
for _ in range(n):
    torch.nn.functional.elu(elu_x)
t2 = time.perf_counter()
print(json.dumps({"step_s": (t1 - t0) / n, "elu_4M_s": (t2 - t1) / n,
                  "capability": torch.backends.cpu.get_cpu_capability()}))
"""


def _run(capability: str | None, args: argparse.Namespace) -> dict:
    env = dict(os.environ)
    env.pop("ATEN_CPU_CAPABILITY", None)
    if capability:
        env["ATEN_CPU_CAPABILITY"] = capability
    out = subprocess.run([sys.executable, "-c", _CHILD, str(args.width), str(args.size[0]), str(args.size[1]),
                          str(args.iterations), str(args.threads)], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=5, help="timed forward+backward passes per setting")
    parser.add_argument("--width", type=float, default=0.25, help="DepthNet width multiplier")
    parser.add_argument("--size", type=int, nargs=2, default=(128, 416), metavar=("H", "W"), help="input size")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1 keeps a shared CPU's load from dominating)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="subprocesses per setting, interleaved; the median is reported (other load on the CPU shows as outliers)")
    args = parser.parse_args()
    print(describe_cpu())
    runs: dict[str | None, list[dict]] = {None: [], "avx2": []}
    for _ in range(args.repeats):
        for capability in runs:
            runs[capability].append(_run(capability, args))
    default, avx2 = ({key: (statistics.median(r[key] for r in rs) if key != "capability" else rs[0][key]) for key in rs[0]}
                     for rs in runs.values())
    print(f"default dispatch ({default['capability']}): {default['step_s']:.3f} s/step, ELU 4M {default['elu_4M_s'] * 1e3:.1f} ms")
    print(f"ATEN_CPU_CAPABILITY=avx2 ({avx2['capability']}): {avx2['step_s']:.3f} s/step, ELU 4M {avx2['elu_4M_s'] * 1e3:.1f} ms")
    print(f"slowdown without avx2: step x{default['step_s'] / avx2['step_s']:.2f}, "
          f"ELU x{default['elu_4M_s'] / avx2['elu_4M_s']:.2f}")


if __name__ == "__main__":
    main()
