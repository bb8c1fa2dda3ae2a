"""``vo-prepare``: build (or finish building) the prepared-triplet cache of a training config.

    vo-prepare --config training/configs/posecnn.yaml data.root=/data/kitti_raw \
        data.eigen_test_split=../shared/data/splits/eigen_test_files.txt [--cache DIR]

Resumable: clips already prepared with the same settings are skipped. ``vo-train`` calls the
same preparation, so running this first is optional (useful on a machine without GPUs). A config
with a ``mix`` section prepares the mixed-in source too, into its own cache (``--cache`` is for
``data``'s).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from training.config import load_train_config
    from training.data import TripletDataset
    from training.data.build import check_data_config, mix_data_config, prepare_from_config

    parser = argparse.ArgumentParser(prog="vo-prepare", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--config", type=Path, required=True, help="training YAML config (its data section is used)")
    parser.add_argument("--cache", type=Path, help="cache folder (default: data.cache_dir, else ~/.cache/ddvo-vo/prepared/...)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. data.root=/data/kitti_raw")
    args = parser.parse_intermixed_args(argv)
    cfg = load_train_config(args.config, args.overrides)
    data = cfg.data if args.cache is None else dataclasses.replace(cfg.data, cache_dir=str(args.cache))
    check_data_config(data, config=str(args.config), command="vo-prepare")
    mixed = mix_data_config(cfg.data, cfg.mix)
    for part in (data, mixed) if mixed is not None else (data,):
        cache = prepare_from_config(part, progress=not args.no_progress)
        dataset = TripletDataset(cache)
        print(f"{cache}: {len(dataset.clips)} clips, {len(dataset)} triplets of "
              f"{dataset.size_hw[1]}x{dataset.size_hw[0]} ({'mix' if part is mixed else 'data'}: {part.source})")
    return 0
