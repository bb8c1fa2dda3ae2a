"""``vo-train``: train the Depth-CNN with one of the paper's configurations.

    vo-train --config training/configs/posecnn.yaml --out runs/synthetic_posecnn \
        data.source=synthetic data.val_sequence=99 model.width=0.25 schedule.epochs=2   # no dataset needed
    vo-train --config training/configs/posecnn.yaml --out runs/posecnn \
        data.root=/data/kitti_raw data.eigen_test_split=../shared/data/splits/eigen_test_files.txt
    vo-train --out runs/ddvo --resume                  # after a crash or kill -9: continues exactly
    vo-train --out runs/ddvo --resume --time-limit 60  # an hour's work, then a checkpoint (exit 3)
    torchrun --nproc_per_node=4 -m training.cli_train --config ... --out ...   # multi-GPU / multi-node
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

import yaml  # noqa: E402

from vo.errors import ConfigError  # noqa: E402


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vo-train", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--config", type=Path, help="YAML config (training/configs/{baseline,posecnn,ddvo,hybrid}.yaml); "
                        "with --resume and no --config, the run's saved config is used")
    parser.add_argument("--out", type=Path, help="output folder (logs, TensorBoard, checkpoints); default runs/<config name>")
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    parser.add_argument("--deterministic", action="store_true",
                        help="deterministic algorithms and seeds (bit-exact reruns and resumes on CPU); same as schedule.deterministic=true")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. in batch jobs)")
    parser.add_argument("--time-limit", type=float, default=0.0, metavar="MIN",
                        help="stop after this many minutes with a checkpoint (exit 3; --resume goes on); 0: no limit. "
                        "Ctrl-C or SIGTERM also stop with a checkpoint after the current step (exit 3)")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. schedule.steps=1000")
    return parser


def main(argv: list[str] | None = None) -> int:
    from training.config import load_train_config
    from training.data.build import check_data_config
    from training.trainer import train

    args = _parser().parse_intermixed_args(argv)
    if args.config is None and not (args.resume and args.out):
        raise ConfigError("--config is required (or --resume with the --out of an existing run)")
    out = args.out or Path("runs") / args.config.stem
    if args.config is not None:
        cfg = load_train_config(args.config, args.overrides)
    else:
        saved = out / "config.yaml"
        if not saved.is_file():
            raise ConfigError(f"{saved}: no saved config to resume from; pass --config")
        cfg = load_train_config(saved, args.overrides, base=yaml.safe_load(saved.read_text())["config"])
    check_data_config(cfg.data, config=str(args.config or out / "config.yaml"))
    if args.deterministic:
        cfg = dataclasses.replace(cfg, schedule=dataclasses.replace(cfg.schedule, deterministic=True))
    if args.time_limit < 0:
        raise ConfigError(f"--time-limit must be at least 0 minutes, got {args.time_limit:g}")
    summary = train(cfg, out, resume=args.resume, progress=not args.no_progress,
                    time_limit_s=args.time_limit * 60.0 if args.time_limit > 0 else None)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"trained {summary.steps} steps; checkpoint {summary.checkpoint}")
        if summary.last:
            print(f"last step: loss {summary.last['total']:.4f}, photometric {summary.last['photometric']:.4f}, "
                  f"mean inverse depth {summary.last['mean_inv_depth']:.4f}")
        for key, value in summary.validation.items():
            print(f"validation {key}: {value:.4f}")
    if summary.time_limited or summary.stopped_by:
        why = summary.stopped_by or f"the time limit ({args.time_limit:g} min)"
        print(f"stopped by {why} at step {summary.steps} of {cfg.schedule.steps}, with a checkpoint; "
              f"go on with: vo-train --out {out} --resume")
        return 3
    return 0


if __name__ == "__main__":
    from vo.cli.entry_points import _launch

    sys.exit(_launch("training.cli_train"))
