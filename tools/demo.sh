#!/usr/bin/env bash
# Set up (tools/setup.sh) and run the main job on the built-in synthetic sequence (no download):
# render it on first use, predict its depth with the shipped model (the learned-depth path), track
# it with DVO, smooth, write, record a Rerun view and evaluate; then the same with ground-truth depth
# (the oracle: what exact depth would give), and one report of both. Extra arguments go to both runs.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
out=outputs/demo
.venv/bin/vo-run --dataset synthetic --seq 00 --depth model --rerun save --out "$out" "$@"
.venv/bin/vo-run --dataset synthetic --seq 00 --depth gt --out "${out}_oracle_gt_depth" --no-progress "$@" >/dev/null
.venv/bin/vo-report "$out" "${out}_oracle_gt_depth" --out "$out/report" >/dev/null
.venv/bin/python - "$out" <<'EOF'
import json, sys
from pathlib import Path

out = Path(sys.argv[1])
print("\nsynthetic world 00, ATE after Sim(3) (snippet ATE: 5-frame, per-snippet scale):")
for label, run in (("shipped depth model", out), ("oracle: ground-truth depth", Path(str(out) + "_oracle_gt_depth"))):
    ev = json.loads((run / "run.json").read_text())["evaluation"]
    print(f"  {label:28s} ATE {ev['ate_rmse_m[sim3]']:.3f} m over {ev['gt_path_length_m']:.0f} m, "
          f"snippet ATE {ev['snippet_ate_mean_m[5-frame,per-snippet-scale]']:.4f} m")
EOF
echo
echo "report: open $out/report/report.html in a browser"
echo "Rerun:  .venv/bin/rerun $out/00.rrd   (the viewer of rerun-sdk, installed in .venv)"
