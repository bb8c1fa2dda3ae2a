"""One exception type per domain; each message names the file and what to fix."""

from __future__ import annotations


class VoError(Exception):
    """Base class of every error this project raises on purpose (the CLI prints it in one line)."""


class DataError(VoError):
    """A dataset folder, image, calibration or depth file is missing or malformed."""


class TrajectoryFileError(VoError):
    """A trajectory file (KITTI or TUM) cannot be read or is inconsistent."""


class ConfigError(VoError):
    """A config file or a key=value override is wrong."""


class ModelError(VoError):
    """A depth model file is missing, unreadable or has the wrong inputs."""
