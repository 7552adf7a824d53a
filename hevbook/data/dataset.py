"""Reading perception datasets as a torch ``Dataset``, with checks, and splitting by episode.

:func:`open_dataset` reads the manifest and checks that every shard is there with its recorded
size; shards are opened lazily, and the first time a shard is opened its sha256 checksum, schema
version, member shapes and dtypes and its episode list are checked against the manifest, so a
damaged file fails with its name and what is wrong instead of training on garbage. A small LRU
cache keeps the last opened shards' arrays in memory (a shard is decompressed whole), so read
samples shard by shard: :class:`ShardGroupedSampler` shuffles that way. When the whole dataset
fits in memory, open it with ``cache_shards=None`` (every shard kept) and shuffle across all of it
with :class:`DatasetShuffleSampler`.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections import OrderedDict

import numpy as np
import torch
from numpy.lib import format as npformat
from torch.utils.data import Dataset, Sampler

from .format import TARGET_FRAMES, DatasetError, read_manifest, shard_members

_INPUT_KEYS = ("images", "camera_valid", "intrinsics", "rotations", "episode", "step", "seed",
               "reference_agent")


class PerceptionDataset(Dataset):
    """The samples of a recorded perception dataset (use :func:`open_dataset`).

    Each item is a dict of

    * ``images``: float32 ``(cameras, 3, H, W)`` in [0, 1] (black for an invalid camera),
    * ``intrinsics`` and ``rotations``: float32 ``(cameras, 3, 3)``, ``K`` and camera-to-body
      ``R`` of each camera,
    * ``camera_valid``: bool ``(cameras,)``, False for a removed agent's cameras,
    * ``target``: float32 ``(classes, h, w)``, the ground truth in the chosen frame,
    * ``episode``, ``step``, ``seed``, ``reference_agent`` (ints) and ``env`` (str),
    * ``agent_poses``: float32 ``(n_agents, 3)`` true poses, only with ``include_poses=True``
      (for analysis and the pose head's supervision; never an input of a model that estimates
      its poses),
    * ``world_poses``: the same poses in the world map's frame (``x`` and ``y`` from the map's
      centre, :attr:`world_map_centre`; the heading as it is), only with ``include_poses=True``,
    * ``visible``: bool ``(h, w)``, the cells of the target frame inside a live camera's frustum
      (:mod:`hevbook.data.visibility`), only where the dataset was recorded with visibility
      (:attr:`has_visibility`; a version 1 dataset never has it).

    Args:
        path: the dataset directory.
        target: the frame of ``item["target"]``: ``"world"``, ``"ego"`` or ``"ego_forward"``.
        cache_shards: how many shards to keep decompressed in memory; ``None`` keeps every
            shard (the whole dataset in memory, for :class:`DatasetShuffleSampler`).
        include_poses: also give each sample's true agent poses (analysis only).

    Raises:
        ValueError: an unknown target frame or a bad ``cache_shards``.
        DatasetError: see :func:`open_dataset`.

    Attributes:
        manifest: the dataset's manifest.
        has_visibility: whether items carry the ``visible`` mask.
        episode_of_sample: int64 ``(len,)``, the episode index of every sample.
        shard_of_sample: int64 ``(len,)``, the shard index of every sample.
    """

    def __init__(self, path: str, target: str = "world", cache_shards: int = 2,
                 include_poses: bool = False):
        if target not in TARGET_FRAMES:
            raise ValueError(f"unknown target frame {target!r}; allowed: {list(TARGET_FRAMES)}")
        if cache_shards is not None and (isinstance(cache_shards, bool)
                                         or not isinstance(cache_shards, int) or cache_shards < 1):
            raise ValueError(f"cache_shards must be a positive integer or None (every shard), "
                             f"got {cache_shards!r}")
        self.path = os.fspath(path)
        self.target = target
        self.include_poses = include_poses
        self.manifest = read_manifest(self.path)
        self.cache_shards = max(len(self.manifest["shards"]), 1) if cache_shards is None \
            else cache_shards
        self.has_visibility = bool(self.manifest.get("visibility"))
        self._members = shard_members(self.manifest)
        shards = self.manifest["shards"]
        for shard in shards:
            file = os.path.join(self.path, shard["file"])
            if not os.path.isfile(file):
                raise DatasetError(f"{file}: missing (the manifest lists it with "
                                   f"{shard['samples']} samples)")
            size = os.path.getsize(file)
            if size != shard["bytes"]:
                raise DatasetError(f"{file}: {size} bytes, the manifest says {shard['bytes']} "
                                   f"(truncated or replaced)")
        counts = np.array([s["samples"] for s in shards], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)])
        self.shard_of_sample = np.repeat(np.arange(len(shards), dtype=np.int64), counts)
        self.episode_of_sample = np.concatenate(
            [np.repeat(np.asarray(s["episodes"], dtype=np.int64), s["episode_lengths"])
             for s in shards] or [np.zeros(0, dtype=np.int64)])
        self._verified: set[int] = set()
        self._cache: OrderedDict[int, dict] = OrderedDict()

    @property
    def world_map_centre(self) -> np.ndarray:
        """World ``(x, y)`` of the world map's centre (the arena's, from the recorded env's
        ground-truth sensor), float32 ``(2,)``."""
        if getattr(self, "_world_map_centre", None) is None:
            from ..envs import make_env

            env = make_env(self.manifest["env"], **self.manifest["env_options"])
            self._world_map_centre = np.asarray(env.ground_truth_sensor("world").center[:2],
                                                dtype=np.float32)
            env.close()
        return self._world_map_centre

    def require_visibility(self, why: str) -> None:
        """Refuse, naming ``why``, what needs the per-cell visibility masks on a dataset
        recorded without them.

        Args:
            why: what asked for them, as the error should say it (``"loss_cells='visible'"``).

        Raises:
            ValueError: when the dataset has no visibility masks.
        """
        if not self.has_visibility:
            raise ValueError(f"{why} needs the visible cells, but the dataset at {self.path} was "
                             f"recorded without visibility masks (record_dataset(..., "
                             f"visibility=True))")

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getstate__(self):  # worker processes start with an empty cache
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()
        return state

    def _load_shard(self, k: int) -> dict:
        """Read shard ``k`` (checked the first time) and keep its arrays in the LRU cache."""
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        shard = self.manifest["shards"][k]
        file = os.path.join(self.path, shard["file"])
        try:
            with open(file, "rb") as f:
                data = f.read()
        except OSError as err:
            raise DatasetError(f"{file}: cannot be read ({err})") from None
        if k not in self._verified:
            self._check_bytes(file, shard, data)
        keys = list(_INPUT_KEYS) + [f"target_{self.target}"]
        if self.include_poses:
            keys.append("agent_poses")
        if self.has_visibility:
            keys.append(f"visible_{self.target}")
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as archive:
                if k not in self._verified:
                    self._check_contents(file, shard, archive)
                arrays = {key: archive[key] for key in keys}
        except DatasetError:
            raise
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as err:
            raise DatasetError(f"{file}: unreadable shard ({err})") from None
        self._verified.add(k)
        self._cache[k] = arrays
        while len(self._cache) > self.cache_shards:
            self._cache.popitem(last=False)
        return arrays

    @staticmethod
    def _check_bytes(file: str, shard: dict, data: bytes) -> None:
        import hashlib

        if len(data) != shard["bytes"]:
            raise DatasetError(f"{file}: {len(data)} bytes, the manifest says {shard['bytes']} "
                               f"(truncated or replaced)")
        digest = hashlib.sha256(data).hexdigest()
        if digest != shard["sha256"]:
            raise DatasetError(f"{file}: sha256 checksum {digest[:12]}... does not match the "
                               f"manifest's {shard['sha256'][:12]}... (the file is corrupt)")

    def _check_contents(self, file: str, shard: dict, archive) -> None:
        n = shard["samples"]
        names = set(archive.files)
        expected = set(self._members) | {"env", "schema_version"}
        missing = sorted(expected - names)
        if missing:
            raise DatasetError(f"{file}: missing members {missing}")
        version = int(archive["schema_version"])
        if version != self.manifest["schema_version"]:
            raise DatasetError(f"{file}: schema version {version} is not supported here: the "
                               f"manifest says version {self.manifest['schema_version']}")
        env = str(archive["env"])
        if env != self.manifest["env"]:
            raise DatasetError(f"{file}: recorded in env {env!r}, the manifest says "
                               f"{self.manifest['env']!r}")
        for key, (shape, dtype) in self._members.items():  # headers only: no decompression
            with archive.zip.open(f"{key}.npy") as member:
                major, _ = npformat.read_magic(member)
                read_header = (npformat.read_array_header_1_0 if major == 1
                               else npformat.read_array_header_2_0)
                got_shape, _, got_dtype = read_header(member)
            if tuple(got_shape) != (n, *shape) or got_dtype != np.dtype(dtype):
                raise DatasetError(
                    f"{file}: member {key} is {got_dtype} {tuple(got_shape)}, expected "
                    f"{dtype} {(n, *shape)} ({n} samples in the manifest)")
        episode = archive["episode"]
        want = np.repeat(np.asarray(shard["episodes"], dtype=np.int64), shard["episode_lengths"])
        if not np.array_equal(episode, want):
            raise DatasetError(f"{file}: its episode indices do not match the manifest's "
                               f"episodes {shard['episodes']}")

    def check(self) -> None:
        """Open and check every shard now (a full read of the dataset)."""
        for k in range(len(self.manifest["shards"])):
            self._load_shard(k)

    def __getitem__(self, index: int) -> dict:
        n = len(self)
        if isinstance(index, torch.Tensor):
            index = int(index)
        if not isinstance(index, (int, np.integer)) or not -n <= index < n:
            raise IndexError(f"sample index {index!r} out of range for {n} samples")
        index = int(index) % n
        k = int(self.shard_of_sample[index])
        j = index - int(self._starts[k])
        a = self._load_shard(k)
        images = torch.from_numpy(np.ascontiguousarray(a["images"][j].transpose(0, 3, 1, 2)))
        item = {
            "images": images.to(torch.float32).div_(255.0),
            "intrinsics": torch.from_numpy(a["intrinsics"][j].copy()),
            "rotations": torch.from_numpy(a["rotations"][j].copy()),
            "camera_valid": torch.from_numpy(a["camera_valid"][j].copy()),
            "target": torch.from_numpy(a[f"target_{self.target}"][j].astype(np.float32)),
            "episode": int(a["episode"][j]),
            "step": int(a["step"][j]),
            "seed": int(a["seed"][j]),
            "reference_agent": int(a["reference_agent"][j]),
            "env": self.manifest["env"],
        }
        if self.include_poses:
            poses = a["agent_poses"][j].astype(np.float32)
            item["agent_poses"] = torch.from_numpy(poses)
            world = poses.copy()
            world[:, :2] -= self.world_map_centre
            item["world_poses"] = torch.from_numpy(world)
        if self.has_visibility:
            item["visible"] = torch.from_numpy(a[f"visible_{self.target}"][j].copy())
        return item


def open_dataset(path: str, target: str = "world", cache_shards: int | None = 2,
                 include_poses: bool = False) -> PerceptionDataset:
    """Open a recorded perception dataset.

    Args:
        path: the dataset directory (``hevbook collect --out``).
        target: the frame of ``item["target"]``: ``"world"`` (the Herd's Eye View), ``"ego"``
            or ``"ego_forward"``.
        cache_shards: how many shards to keep decompressed in memory; ``None``: all of them.
        include_poses: also give each sample's true agent poses (analysis only).

    Returns:
        A :class:`PerceptionDataset`.

    Raises:
        ValueError: an unknown target frame.
        DatasetError: no manifest, another schema version, or a listed shard that is missing or
            of the wrong size; later, on first reading a shard, a bad checksum or contents.
    """
    return PerceptionDataset(path, target=target, cache_shards=cache_shards,
                             include_poses=include_poses)


def split_by_episode(dataset: PerceptionDataset, fraction: float,
                     seed: int = 0) -> tuple[list[int], list[int]]:
    """Split sample indices into training and validation by holding out whole episodes, so no
    scene of a validation episode (nor its near-copy a decision earlier) is trained on.

    Args:
        dataset: a :class:`PerceptionDataset`.
        fraction: the share of episodes held out, in (0, 1); at least one episode goes to each
            side.
        seed: which episodes are held out.

    Returns:
        ``(train_indices, validation_indices)``, each in increasing order.

    Raises:
        ValueError: ``fraction`` outside (0, 1), or fewer than two episodes.
    """
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float)) \
            or not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be a number in (0, 1), got {fraction!r}")
    episodes = np.unique(dataset.episode_of_sample)
    if episodes.size < 2:
        raise ValueError(f"splitting by episode needs at least 2 episodes, the dataset at "
                         f"{dataset.path} has {episodes.size}")
    held = int(round(fraction * episodes.size))
    held = min(max(held, 1), episodes.size - 1)
    rng = np.random.default_rng(seed)
    validation = rng.choice(episodes, size=held, replace=False)
    is_val = np.isin(dataset.episode_of_sample, validation)
    return np.flatnonzero(~is_val).tolist(), np.flatnonzero(is_val).tolist()


class EpochShuffledSampler(Sampler):
    """The base of the dataset's samplers: ``indices`` drawn in an order that ``seed`` and the
    epoch set by :meth:`~hevbook.data.dataset.EpochShuffledSampler.set_epoch` decide, so every
    epoch is shuffled anew and reproducibly.
    Subclasses set ``indices``, ``seed`` and ``epoch`` and define ``__iter__``.
    """

    indices: np.ndarray
    seed: int
    epoch: int

    def set_epoch(self, epoch: int) -> None:
        """Use the shuffle of ``epoch`` from the next iteration on.

        Args:
            epoch: the epoch number; with ``seed`` it seeds the shuffle.
        """
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.indices)


class ShardGroupedSampler(EpochShuffledSampler):
    """Shuffled indices that visit shards a few at a time, so the shard cache is not thrashed:
    each epoch the shards are shuffled, taken ``group`` at a time, and the samples of a group
    are shuffled together.

    Args:
        dataset: a :class:`PerceptionDataset`.
        indices: the sample indices to draw from (e.g. the training side of
            :func:`split_by_episode`); default all.
        group: shards mixed at once; at most the dataset's ``cache_shards``.
        seed: the shuffle; call
            :meth:`~hevbook.data.dataset.EpochShuffledSampler.set_epoch` to change it every
            epoch.

    Raises:
        ValueError: for a ``group`` below 1.
    """

    def __init__(self, dataset: PerceptionDataset, indices=None, group: int | None = None,
                 seed: int = 0):
        self.indices = np.arange(len(dataset)) if indices is None else np.asarray(indices)
        self.shard = dataset.shard_of_sample[self.indices] if len(self.indices) else \
            np.zeros(0, dtype=np.int64)
        self.group = dataset.cache_shards if group is None else int(group)
        if self.group < 1:
            raise ValueError(f"group must be a positive integer, got {group!r}")
        self.seed, self.epoch = seed, 0

    def __iter__(self):
        rng = np.random.default_rng([self.seed, self.epoch])
        shards = rng.permutation(np.unique(self.shard))
        for g in range(0, len(shards), self.group):
            chosen = self.indices[np.isin(self.shard, shards[g:g + self.group])]
            yield from (int(i) for i in rng.permutation(chosen))


class DatasetShuffleSampler(EpochShuffledSampler):
    """Indices shuffled across the whole dataset every epoch, the alternative to
    :class:`ShardGroupedSampler`'s mixing of a few shards at a time. Every shard is read in every
    stretch of the epoch, so the dataset must be held in memory whole: open it with
    ``cache_shards=None``.

    Args:
        dataset: a :class:`PerceptionDataset` whose cache holds every shard the indices touch.
        indices: the sample indices to draw from; default all.
        seed: the shuffle; call
            :meth:`~hevbook.data.dataset.EpochShuffledSampler.set_epoch` to change it every
            epoch.

    Raises:
        ValueError: where the dataset's ``cache_shards`` is smaller than the number of shards
            the indices touch (the shuffle would decompress a shard at almost every sample).
    """

    def __init__(self, dataset: PerceptionDataset, indices=None, seed: int = 0):
        self.indices = np.arange(len(dataset)) if indices is None else np.asarray(indices,
                                                                                   dtype=np.int64)
        touched = np.unique(dataset.shard_of_sample[self.indices]).size if len(self.indices) \
            else 0
        if dataset.cache_shards < touched:
            raise ValueError(f"DatasetShuffleSampler reads {touched} shards in any order, the "
                             f"dataset keeps {dataset.cache_shards} in memory; open it with "
                             f"cache_shards=None (all shards) or use ShardGroupedSampler")
        self.seed, self.epoch = seed, 0

    def __iter__(self):
        rng = np.random.default_rng([self.seed, self.epoch])
        yield from (int(i) for i in rng.permutation(self.indices))
