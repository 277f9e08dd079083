"""Datasets: the HDF5 episode store (schema in docs/data_format.md)."""
from diwa.data.hdf5 import (
    IMAGE_PREFIX,
    SCHEMA_VERSION,
    Episode,
    EpisodeReader,
    EpisodeWriter,
    file_digest,
)

__all__ = ["IMAGE_PREFIX", "SCHEMA_VERSION", "Episode", "EpisodeReader", "EpisodeWriter", "file_digest"]
