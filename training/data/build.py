"""From a ``DataConfig`` to a prepared-triplet cache: which clips, where the cache lives."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

from training.data.clips import (
    ODOMETRY_TRAIN_SEQUENCES,
    Clip,
    cityscapes_clips,
    kitti_odometry_clips,
    kitti_raw_clips,
    synthetic_clips,
)
from training.data.prepare import prepare_cache
from vo.errors import ConfigError

_PREPARE_KEYS = ("source", "root", "sequences", "cameras", "eigen_test_split", "cityscapes_split", "synth_frames",
                 "height", "width", "min_flow_px")


def synthetic_root(data) -> Path:
    """Where synthetic worlds are rendered: ``data.root`` or ``vo.data.synth.default_cache_dir()``."""
    if data.root:
        return Path(data.root)
    from vo.data.synth import default_cache_dir

    return default_cache_dir()


def validation_root(data) -> Path:
    """Where the held-out synthetic world ``data.val_sequence`` is rendered: beside the training worlds
    for synthetic (and prepared) data, in ``default_cache_dir()`` when ``data.root`` is a real dataset."""
    if data.source in ("synthetic", "prepared"):
        return synthetic_root(data)
    from vo.data.synth import default_cache_dir

    return default_cache_dir()


#: The overrides of a run that needs no dataset (docs/training.md, "Quick start"); quoted by the errors below.
SYNTHETIC_OVERRIDES = "data.source=synthetic data.val_sequence=99 model.width=0.25 schedule.epochs=2"
_REQUIRED_KEYS = {
    "kitti_raw": (("root", "the KITTI raw root holding DATE/DATE_drive_XXXX_sync/"),
                  ("eigen_test_split", "the Eigen test list whose drives stay out of training, e.g. "
                                       "../shared/data/splits/eigen_test_files.txt")),
    "kitti_odometry": (("root", "the KITTI odometry root holding sequences/NN/"),),
    "cityscapes": (("root", "the Cityscapes root holding leftImg8bit_sequence/ and camera/"),),
    "prepared": (("cache_dir", "a folder written by vo-prepare"),),
    "synthetic": (),
}


def check_data_config(data, *, config: str = "training/configs/posecnn.yaml", command: str = "vo-train",
                      section: str = "data") -> None:
    """Refuse a ``DataConfig`` whose source lacks the keys it needs, before anything is read or written.

    The message names every missing key, shows the override that sets it, and a synthetic-data
    command that needs no dataset (``config`` and ``command``: the YAML and the command the user ran;
    ``section``: the config section the keys are in, ``data`` or ``mix``).
    """
    if data.source not in _REQUIRED_KEYS:
        raise ConfigError(f"{section}.source={data.source!r} is not one of {', '.join(_REQUIRED_KEYS)}")
    missing = [(key, what) for key, what in _REQUIRED_KEYS[data.source] if not getattr(data, key)]
    if not missing:
        return
    needs = " and ".join(f"{section}.{key} ({what})" for key, what in missing)
    example = " ".join(f"{section}.{key}=/path/to/{'eigen_test_files.txt' if key == 'eigen_test_split' else data.source}"
                       for key, _ in missing)
    raise ConfigError(
        f"{section}.source={data.source} needs {needs}, which {'is' if len(missing) == 1 else 'are'} not set; add "
        f"{'it as an override' if len(missing) == 1 else 'them as overrides'}, e.g. {command} --config {config} {example}. "
        f"Without a dataset, train on rendered synthetic worlds instead (docs/training.md, Quick start): "
        f"vo-train --config {config} --out runs/synthetic_{Path(config).stem} {SYNTHETIC_OVERRIDES}"
        f"{' data.root=' if data.root else ''}"
    )


def mix_data_config(data, mix):
    """The ``DataConfig`` of the mixed-in source ``mix`` (a ``MixConfig``): its own source keys with
    ``data``'s size and preparation settings; None when ``mix.source`` is empty.

    Raises:
        ConfigError: the mix lacks a key its source needs (named as ``mix.<key>``).
    """
    if not mix.source:
        return None
    sequences = mix.sequences if mix.sequences or mix.source != "synthetic" else type(data)().sequences
    mixed = dataclasses.replace(data, source=mix.source, root=mix.root, sequences=tuple(sequences),
                                cameras=tuple(mix.cameras), eigen_test_split=mix.eigen_test_split,
                                cache_dir=mix.cache_dir, val_sequence="")
    check_data_config(mixed, section="mix")
    return mixed


def clips_from_config(data) -> list[Clip]:
    """The clips a ``DataConfig`` names (see ``training/config.py`` for the keys)."""
    check_data_config(data)
    if data.source == "synthetic":
        return synthetic_clips(synthetic_root(data), data.sequences, frames=data.synth_frames, width=data.width,
                               height=data.height, cameras=data.cameras, look=data.synth_look)
    if data.source == "kitti_raw":
        return kitti_raw_clips(data.root, data.eigen_test_split, cameras=data.cameras)
    if data.source == "kitti_odometry":
        return kitti_odometry_clips(data.root, data.sequences or ODOMETRY_TRAIN_SEQUENCES, cameras=data.cameras)
    if data.source == "cityscapes":
        return cityscapes_clips(data.root, data.cityscapes_split)
    raise ConfigError(f"data.source={data.source!r} has no clips; expected synthetic, kitti_raw, kitti_odometry or "
                      "cityscapes")


def settings_digest(data) -> str:
    """Short hash of the settings that change the prepared triplets (the classic look is left out,
    so caches prepared before looks existed keep their names)."""
    settings = {k: getattr(data, k) for k in _PREPARE_KEYS}
    if data.source == "synthetic" and data.synth_look != "classic":
        settings["synth_look"] = data.synth_look
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=list).encode()).hexdigest()[:12]


def cache_dir_for(data) -> Path:
    """``data.cache_dir``, or ``$VO_CACHE_DIR/prepared/<source>-<hash>`` (default ``~/.cache/ddvo-vo``)."""
    if data.cache_dir:
        return Path(data.cache_dir)
    base = Path(os.environ.get("VO_CACHE_DIR", Path.home() / ".cache" / "ddvo-vo"))
    return base / "prepared" / f"{data.source}-{settings_digest(data)}"


def prepare_from_config(data, *, progress: bool = True) -> Path:
    """Prepare (or finish preparing) the cache of ``data``; returns the cache folder."""
    check_data_config(data)
    cache = cache_dir_for(data)
    if data.source == "prepared":
        return cache
    prepare_cache(clips_from_config(data), cache, size_hw=(data.height, data.width), min_flow_px=data.min_flow_px,
                  progress=progress)
    return cache
