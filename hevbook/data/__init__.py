"""Perception datasets: record camera images with their ground truth, and read them back.

* :func:`~hevbook.data.recorder.record_dataset` (``hevbook collect``) plays a team and writes
  shards of episodes.
* :func:`~hevbook.data.dataset.open_dataset` reads them as a torch ``Dataset``;
  :func:`~hevbook.data.dataset.split_by_episode` holds out whole episodes for validation.
* :mod:`hevbook.data.format` documents the layout on disk (schema version
  :data:`~hevbook.data.format.SCHEMA_VERSION`).
* :mod:`hevbook.data.visibility` computes the per-cell visibility masks the recorder can store;
  :mod:`hevbook.data.augment` flips a sample east-west.
"""

from .augment import flip_east_west, mirror_camera_order
from .dataset import (DatasetShuffleSampler, PerceptionDataset, ShardGroupedSampler, open_dataset,
                      split_by_episode)
from .format import SCHEMA_VERSION, DatasetError
from .recorder import DEFAULT_SAMPLES_PER_SHARD, record_dataset
from .visibility import visible_cells

__all__ = ["DEFAULT_SAMPLES_PER_SHARD", "DatasetError", "DatasetShuffleSampler",
           "PerceptionDataset", "SCHEMA_VERSION", "ShardGroupedSampler", "flip_east_west",
           "mirror_camera_order", "open_dataset", "record_dataset", "split_by_episode",
           "visible_cells"]
