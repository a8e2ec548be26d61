"""What the MCAP files we read and write share: library versions and the writer's settings."""

from __future__ import annotations

import importlib.metadata
from typing import BinaryIO

from mcap.writer import CompressionType, Writer

from pipeline import __version__

#: Nanoseconds per second: MCAP log times and ROS / Foxglove stamps are integer nanoseconds.
NS = 1_000_000_000
#: Topic of the Foxglove ``FrameTransforms`` channel of every file we write (the TF tree, as in ROS).
TF_TOPIC = "/tf"


def package_version(dist: str) -> str:
    """The installed version of distribution ``dist`` (``"?"`` where it is not installed)."""
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "?"


def start_writer(fh: BinaryIO) -> Writer:
    """An MCAP writer on ``fh``, started: zstd chunks of 1 MiB, library ``dsmc-pipeline <v>; mcap <v>``."""
    w = Writer(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
    w.start(profile="", library=f"dsmc-pipeline {__version__}; mcap {package_version('mcap')}")
    return w
