"""Perception datasets: record camera images with their ground truth, and read them back.

* :func:`~hevbook.data.recorder.record_dataset` (``hevbook collect``) plays a team and writes
  shards of episodes.
* :func:`~hevbook.data.dataset.open_dataset` reads them as a torch ``Dataset``;
  :func:`~hevbook.data.dataset.split_by_episode` holds out whole episodes for validation.
* :mod:`hevbook.data.format` documents the layout on disk (schema version
  :data:`~hevbook.data.format.SCHEMA_VERSION`).
"""

from .dataset import PerceptionDataset, ShardGroupedSampler, open_dataset, split_by_episode
from .format import SCHEMA_VERSION, DatasetError
from .recorder import DEFAULT_SAMPLES_PER_SHARD, record_dataset

__all__ = ["DEFAULT_SAMPLES_PER_SHARD", "DatasetError", "PerceptionDataset", "SCHEMA_VERSION",
           "ShardGroupedSampler", "open_dataset", "record_dataset", "split_by_episode"]
