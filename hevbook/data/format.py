"""The perception dataset on disk (schema version 2; version 1 is still read): a directory of
shards and a manifest.

A perception sample is one scene, seen at one decision of an episode: what every agent's cameras
see, where each camera points on its agent, and the top-down ground truth the perception model
must produce (design notes: :ref:`design-grid-sensors`, :ref:`design-cameras`). ``hevbook collect``
and
:func:`hevbook.data.record_dataset <hevbook.data.recorder.record_dataset>` write it;
:func:`hevbook.data.open_dataset <hevbook.data.dataset.open_dataset>` reads it.

Layout
------
::

    DIR/
      manifest.json       what the dataset is, and the list of finished shards
      shard-00000.npz     whole episodes, arrays stacked over their samples
      shard-00001.npz
      ...

A shard is a ``.npz`` archive, the format of ``np.savez_compressed`` (a zip of ``.npy`` members,
deflated), written with a fixed member date so that the same samples give the same bytes and the
same checksum. Every shard holds whole episodes, so a resumed recording never splits one. A shard
closes at the first episode end at or after ``samples_per_shard`` samples, and at the end of the
recording. Shards and the manifest are written atomically: a temporary file in the same
directory, flushed and fsynced, then ``os.replace``; the manifest is rewritten after every shard,
so it only ever lists complete shards.

A sample is one decision ``step`` of one ``episode``: the scene the team's actions were chosen
from, from the reset (step 0) to the last decision (the scene after the episode's final step is
not a sample). Cameras are ordered by agent slot, then by the agent's camera: camera
``c = agent * cameras_per_agent + k``, agent 0's cameras first. Every slot of
``env.possible_agents`` has its cameras in every sample; the cameras of an agent removed from the
episode (Dungeon Escape) hold black images and ``camera_valid`` False.

Shard members (``N`` samples, ``C = n_agents * cameras_per_agent`` cameras, images ``H x W``,
ground truth ``classes x h x w``):

=======================  ====================  =========  ========================================
member                   shape                 dtype      meaning
=======================  ====================  =========  ========================================
``images``               ``N, C, H, W, 3``     uint8      RGB camera images
``camera_valid``         ``N, C``              bool       False for a removed agent's cameras
``intrinsics``           ``N, C, 3, 3``        float32    pinhole ``K`` of each camera (pixels)
``rotations``            ``N, C, 3, 3``        float32    ``R`` camera to agent body of each camera
``target_world``         ``N, classes, h, w``  uint8      ground truth, world frame (the HEV)
``target_ego``           ``N, classes, h, w``  uint8      ground truth, ego frame
``target_ego_forward``   ``N, classes, h, w``  uint8      ground truth, ego-forward frame
``reference_agent``      ``N``                 int64      agent the ego frames are centred on: the
                                                          lowest-index live agent
``agent_poses``          ``N, n_agents, 3``    float64    true ``(x, y, heading)`` of every agent
                                                          (last pose if removed)
``seed``                 ``N``                 int64      the episode's reset seed
``episode``              ``N``                 int64      episode index in the dataset
``step``                 ``N``                 int64      decision index in the episode
``env``                  ``()``                str        env name
``schema_version``       ``()``                int64      the manifest's ``schema_version``
``visible_world``        ``N, h, w``           bool       cells inside a live camera's frustum
``visible_ego``          ``N, h, w``           bool       in each frame (see
``visible_ego_forward``  ``N, h, w``           bool       :mod:`hevbook.data.visibility`); only
                                                          where the manifest's ``visibility`` is
                                                          set (version 2)
=======================  ====================  =========  ========================================

The ground truth is occupancy (a cell is set when any part of a footprint covers it), so it is
stored as 0/1 bytes; the reader returns float32. ``agent_poses`` is there for analysis (where
was the team when the model failed?) and is never a model input: the Herd's Eye View model must
localise from pixels, so each sample gives ``K`` and ``R`` per camera but not the agent's place
in the world (:ref:`design notes <design-cameras>`). :func:`~hevbook.data.dataset.open_dataset`
leaves the
poses out unless asked.

``manifest.json`` holds: ``format`` (``"hevbook-perception"``), ``schema_version``,
``hevbook_version``, ``env``, ``frame`` (of the recording team's controller), ``env_options``
(every option, resolved), ``policy``, ``seed`` and ``episode_seed_rule`` (episode ``e`` is
reset with ``seed + e``), ``episodes_requested``, ``episodes_recorded``, ``complete``,
``samples``, ``samples_per_shard``, ``episode_steps`` (the recording's cap on decisions per
episode, or null; version 2), ``visibility`` (null, or ``{"max_range", "occlusion"}`` when the
shards hold the ``visible_*`` masks; version 2),
``image_size`` (width, height), ``n_agents``, ``cameras_per_agent``, ``n_cameras``,
``camera_agent`` (the agent slot of each camera), ``camera_K`` (3 x 3), ``camera_rotations``
(``cameras_per_agent x 3 x 3``, camera to body), ``classes`` (ground-truth channel names),
``grid_shapes`` (per frame, rows x columns), ``gt_cell_size``, and ``shards``: for each, ``file``,
``samples``, ``episodes`` (indices), ``episode_lengths``, ``bytes`` and ``sha256``.

Version history: 1, the first version. 2 adds the optional per-cell visibility masks
(``visible_*`` members, the manifest's ``visibility``) and the manifest's ``episode_steps``; a
version 1 dataset reads as a version 2 one without masks.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from typing import Callable

import numpy as np

#: version of this layout, the one new recordings are written in.
SCHEMA_VERSION = 2
#: the versions a reader accepts (1 has no visibility masks).
READABLE_SCHEMA_VERSIONS = (1, 2)
FORMAT_NAME = "hevbook-perception"
MANIFEST_NAME = "manifest.json"
TARGET_FRAMES = ("world", "ego", "ego_forward")
#: the date written into every zip member, so equal samples give equal shard bytes.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
#: prefix of the temporary files of atomic writes (removed by a resumed recording).
TEMP_PREFIX = ".tmp-"


class DatasetError(ValueError):
    """A perception dataset on disk is missing, corrupt, of another version, or does not match
    what was asked of it."""


def shard_name(index: int) -> str:
    """The file name of shard ``index``: ``shard-00000.npz``.

    Args:
        index: the shard's position in the manifest, from 0.

    Returns:
        The file name, without a directory.
    """
    return f"shard-{index:05d}.npz"


def shard_members(manifest: dict) -> dict[str, tuple[tuple, str]]:
    """Member name -> (shape without the leading sample axis, dtype) of a shard of ``manifest``.

    Args:
        manifest: a dataset manifest (see :func:`read_manifest`).

    Returns:
        ``{member: (shape, dtype name)}``.
    """
    width, height = manifest["image_size"]
    cams, classes = manifest["n_cameras"], len(manifest["classes"])
    members = {
        "images": ((cams, height, width, 3), "uint8"),
        "camera_valid": ((cams,), "bool"),
        "intrinsics": ((cams, 3, 3), "float32"),
        "rotations": ((cams, 3, 3), "float32"),
    }
    for frame in TARGET_FRAMES:
        members[f"target_{frame}"] = ((classes, *manifest["grid_shapes"][frame]), "uint8")
    members.update({
        "reference_agent": ((), "int64"),
        "agent_poses": ((manifest["n_agents"], 3), "float64"),
        "seed": ((), "int64"),
        "episode": ((), "int64"),
        "step": ((), "int64"),
    })
    if manifest.get("visibility"):
        for frame in TARGET_FRAMES:
            members[f"visible_{frame}"] = (tuple(manifest["grid_shapes"][frame]), "bool")
    return members


def _fsync_dir(directory: str) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # some file systems do not open directories
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path: str, write: Callable) -> None:
    """Write ``path`` through ``write(file)`` into a temporary file beside it, fsync it and
    rename it over ``path``, so a reader or a crash sees the old file or the new one, whole.

    Args:
        path: the file to write.
        write: ``write(file)`` writes the contents into a binary file object.

    Raises:
        OSError: when the file cannot be written (the temporary file is removed).
    """
    directory, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(directory, f"{TEMP_PREFIX}{name}.{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    _fsync_dir(directory)


def write_shard(path: str, arrays: dict[str, np.ndarray], compresslevel: int = 6) -> dict:
    """Write ``arrays`` as an ``.npz`` shard atomically.

    The archive is what ``np.savez_compressed`` writes (deflated ``.npy`` members, readable by
    ``np.load``), with a fixed member date so that it is reproducible byte for byte.

    Args:
        path: the ``.npz`` file to write.
        arrays: member name -> array (no object arrays).
        compresslevel: the deflate level, 0 to 9.

    Returns:
        ``{"bytes": size, "sha256": hex digest}`` of the file written.
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED,
                         compresslevel=compresslevel) as archive:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o600 << 16
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
    data = buffer.getvalue()
    write_atomic(path, lambda f: f.write(data))
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def write_manifest(directory: str, manifest: dict) -> None:
    """Write ``manifest.json`` into ``directory`` atomically.

    Args:
        directory: the dataset directory.
        manifest: the manifest, JSON-serialisable.
    """
    text = json.dumps(manifest, indent=1) + "\n"
    write_atomic(os.path.join(directory, MANIFEST_NAME), lambda f: f.write(text.encode()))


_MANIFEST_KEYS = ("schema_version", "env", "image_size", "n_agents", "cameras_per_agent",
                  "n_cameras", "camera_K", "camera_rotations", "classes", "grid_shapes", "shards")


def read_manifest(directory: str) -> dict:
    """Read and check ``DIR/manifest.json``.

    Args:
        directory: the dataset directory.

    Returns:
        The manifest as a dict.

    Raises:
        DatasetError: no manifest, unreadable JSON, another format or schema version, missing
            fields, or a shard list that does not add up.
    """
    path = os.path.join(directory, MANIFEST_NAME)
    if not os.path.isfile(path):
        what = "no such directory" if not os.path.isdir(directory) else "no manifest.json in it"
        raise DatasetError(f"{path}: not a perception dataset ({what})")
    try:
        with open(path, encoding="utf-8") as f:
            manifest = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: unreadable manifest ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path}: not a {FORMAT_NAME} manifest")
    version = manifest.get("schema_version")
    if isinstance(version, bool) or version not in READABLE_SCHEMA_VERSIONS:
        raise DatasetError(f"{path}: schema version {version!r} is not supported; this hevbook "
                           f"reads versions {list(READABLE_SCHEMA_VERSIONS)}")
    missing = [k for k in _MANIFEST_KEYS if k not in manifest]
    if missing:
        raise DatasetError(f"{path}: missing fields {missing}")
    for k, shard in enumerate(manifest["shards"]):
        if (not isinstance(shard, dict) or shard.get("file") != shard_name(k)
                or sum(shard.get("episode_lengths", [])) != shard.get("samples")
                or len(shard.get("episodes", [])) != len(shard.get("episode_lengths", []))):
            raise DatasetError(f"{path}: shard entry {k} is malformed: {shard!r}")
    return manifest


def sha256_file(path: str, chunk: int = 1 << 22) -> str:
    """The sha256 hex digest of a file.

    Args:
        path: the file.
        chunk: bytes read at a time.

    Returns:
        The digest as 64 hex digits.
    """
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                return digest.hexdigest()
            digest.update(block)
