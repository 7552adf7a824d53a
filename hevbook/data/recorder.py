"""Recording perception datasets: a team plays, every agent's cameras and the ground truth are kept.

:func:`record_dataset` plays episodes of a team policy (the scripted heuristic, random actions,
or any ``policy(env, observations) -> actions``), renders every live agent's cameras at every
decision with :class:`hevbook.render.raster.SceneRenderer`, draws the ground truth in the three
frames, and writes shards of whole episodes (the layout is in :mod:`hevbook.data.format`).

Episode ``e`` is reset with seed ``seed + e`` and played by a fresh policy (the heuristic, or
``RandomPolicy(seed + e)``), so any episode can be replayed alone, and a recording resumed after
an interruption gives the same samples as one that ran straight through.

For scenes that vary, record many short episodes: ``episode_steps`` stops each episode's
recording after that many decisions without touching the env (its ``max_steps``, and with it
the time penalty per decision, stay as they are), and every reset draws a fresh layout from its
seed. ``visibility=True`` also stores, per sample and frame, which map cells lie inside a live
camera's frustum (:mod:`hevbook.data.visibility`), with ``visibility_occlusion=True`` only those
with a clear line of sight.
"""

from __future__ import annotations

import os
import sys
from typing import Callable

import numpy as np

from .format import (FORMAT_NAME, MANIFEST_NAME, SCHEMA_VERSION, TARGET_FRAMES, TEMP_PREFIX,
                     DatasetError, read_manifest, shard_name, write_manifest, write_shard)
from .visibility import visible_cells

#: default shard size target, in samples: about 60 MB of images per shard at the book's
#: 120 x 56 with 6 cameras, small enough to hold two shards in memory while reading.
DEFAULT_SAMPLES_PER_SHARD = 512
POLICIES = ("heuristic", "random")

# Fields of the manifest that a resumed recording must share with the one it continues.
_RESUME_FIELDS = ("env", "frame", "env_options", "policy", "seed", "samples_per_shard",
                  "image_size", "n_cameras", "camera_K", "camera_rotations", "classes",
                  "grid_shapes", "episode_steps", "visibility")


def _default_rig(env, image_size):
    from ..render.camera import CameraRig
    return CameraRig.for_env(env, image_size=image_size)


def _default_renderer(env, rig):
    from ..render.raster import SceneRenderer
    return SceneRenderer(env, rig)


def _plain(value):
    """``value`` as JSON would give it back (tuples become lists, numpy scalars numbers)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _is_int(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, np.integer))


def _check_arguments(env_name, episodes, policy, seed, samples_per_shard, image_size,
                     env_options, frame):
    from ..envs import ENVS

    if env_name not in ENVS:
        raise ValueError(f"unknown env {env_name!r}; allowed: {sorted(ENVS)}")
    if not _is_int(episodes) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if not _is_int(seed) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not _is_int(samples_per_shard) or samples_per_shard < 1:
        raise ValueError(f"samples_per_shard must be a positive integer, got "
                         f"{samples_per_shard!r}")
    if image_size is not None and (
            not isinstance(image_size, (tuple, list)) or len(image_size) != 2
            or not all(_is_int(v) and v >= 8 for v in image_size)):
        raise ValueError(f"image_size must be None or (width, height), two integers of at "
                         f"least 8, got {image_size!r}")
    if env_options is not None and not isinstance(env_options, dict):
        raise ValueError(f"env_options must be a dict of env options or None, got "
                         f"{type(env_options).__name__}")
    if frame not in TARGET_FRAMES:
        raise ValueError(f"unknown frame {frame!r}; allowed: {list(TARGET_FRAMES)}")
    if isinstance(policy, str):
        if policy not in POLICIES:
            raise ValueError(f"unknown policy {policy!r}; allowed: {list(POLICIES)} or a "
                             f"callable policy(env, observations) -> actions")
    elif not callable(policy):
        raise ValueError(f"policy must be one of {list(POLICIES)} or a callable "
                         f"policy(env, observations) -> actions, got {policy!r}")


def _policy_name(policy) -> str:
    if isinstance(policy, str):
        return policy
    return getattr(policy, "__name__", type(policy).__name__)


def _episode_policy(policy, env_name: str, episode_seed: int):
    """A fresh team policy for one episode (a callable given by the caller is used as it is)."""
    if policy == "heuristic":
        from ..envs.heuristics import heuristic_policy
        return heuristic_policy(env_name)
    if policy == "random":
        from ..envs.rollout import RandomPolicy
        return RandomPolicy(episode_seed)
    return policy


def _describe(env, env_name, frame, policy, seed, samples_per_shard, episodes, rig,
              image_size, episode_steps=None, visibility=None) -> dict:
    """The manifest of a new recording (no shards yet)."""
    import hevbook

    cpa = int(rig.n_cameras)
    K = np.asarray(rig.camera.K, dtype=np.float64)
    R = np.asarray(rig.rotations(), dtype=np.float64)
    if K.shape != (3, 3) or R.shape != (cpa, 3, 3):
        raise ValueError(f"camera rig gives K of shape {K.shape} and rotations of shape "
                         f"{R.shape}; expected (3, 3) and ({cpa}, 3, 3)")
    width, height = image_size
    shapes = {f: list(env.ground_truth_sensor(f).obs_shape[1:]) for f in TARGET_FRAMES}
    return {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "hevbook_version": hevbook.__version__,
        "env": env_name,
        "frame": frame,
        "env_options": _plain(env.options),
        "policy": _policy_name(policy),
        "seed": int(seed),
        "episode_seed_rule": "episode e is reset with seed + e",
        "episodes_requested": int(episodes),
        "episodes_recorded": 0,
        "complete": False,
        "samples": 0,
        "samples_per_shard": int(samples_per_shard),
        "image_size": [int(width), int(height)],
        "n_agents": int(env.n_agents),
        "cameras_per_agent": cpa,
        "n_cameras": int(env.n_agents) * cpa,
        "camera_agent": [a for a in range(env.n_agents) for _ in range(cpa)],
        "camera_K": _plain(K),
        "camera_rotations": _plain(R),
        "classes": [c.name for c in env.GT_CHANNELS],
        "grid_shapes": shapes,
        "gt_cell_size": float(env.gt_cell_size),
        "episode_steps": episode_steps,
        "visibility": visibility,
        "shards": [],
    }


def _record_episode(env, manifest, episode, episode_seed, policy, rig, make_renderer):
    """Play one episode (the first ``manifest["episode_steps"]`` decisions of it, when set);
    returns its samples as stacked arrays (the shard members)."""
    cams, cpa, n_agents = manifest["n_cameras"], manifest["cameras_per_agent"], env.n_agents
    width, height = manifest["image_size"]
    K = np.asarray(manifest["camera_K"], dtype=np.float32)
    R = np.asarray(manifest["camera_rotations"], dtype=np.float32)
    intrinsics = np.broadcast_to(K, (cams, 3, 3))
    rotations = np.tile(R, (n_agents, 1, 1))
    obs, _ = env.reset(seed=episode_seed)
    team = _episode_policy(policy, manifest["env"], episode_seed)
    renderer = make_renderer(env, rig)
    rows: dict[str, list] = {k: [] for k in ("images", "camera_valid", "reference_agent",
                                             "agent_poses", *[f"target_{f}" for f in
                                                              TARGET_FRAMES])}
    limit = manifest.get("episode_steps")
    visibility = manifest.get("visibility")
    sensors = {f: env.ground_truth_sensor(f) for f in TARGET_FRAMES} if visibility else {}
    for f in sensors:
        rows[f"visible_{f}"] = []
    while env.agents and (limit is None or len(rows["images"]) < limit):
        alive = np.asarray(env._alive, dtype=bool).copy()
        images = np.zeros((cams, height, width, 3), dtype=np.uint8)
        live = [int(i) for i in np.flatnonzero(alive)]
        if hasattr(renderer, "render_all"):  # one scene for all agents
            by_agent = {env.agent_name_mapping[a]: v for a, v in renderer.render_all().items()}
            if sorted(by_agent) != live:
                raise ValueError(f"the renderer drew agents {sorted(by_agent)}, the live agents "
                                 f"are {live}")
        else:
            by_agent = {i: renderer.render_agent(i) for i in live}
        for i, views in by_agent.items():
            if views.shape != (cpa, height, width, 3) or views.dtype != np.uint8:
                raise ValueError(f"the renderer gave agent {i} images of shape {views.shape} "
                                 f"and dtype {views.dtype}; expected ({cpa}, {height}, {width}, "
                                 f"3) uint8")
            images[i * cpa:(i + 1) * cpa] = views
        reference = int(np.flatnonzero(alive)[0])
        for f in TARGET_FRAMES:
            grid = env.ground_truth(f, reference_agent=reference)
            target = grid.astype(np.uint8)
            if not np.array_equal(target, grid):
                raise ValueError(f"ground truth of {manifest['env']} in frame {f} is not 0/1 "
                                 f"occupancy; schema version {SCHEMA_VERSION} stores bytes")
            rows[f"target_{f}"].append(target)
        rows["images"].append(images)
        rows["camera_valid"].append(np.repeat(alive, cpa))
        rows["reference_agent"].append(reference)
        poses = np.array(env.agent_poses(), dtype=np.float64)
        rows["agent_poses"].append(poses)
        for f, sensor in sensors.items():
            centers = sensor.cell_centers(sensor.poses(poses[reference])[0])
            rows[f"visible_{f}"].append(visible_cells(
                centers, poses, alive, rig, visibility["max_range"],
                occluders=env.footprints() if visibility["occlusion"] else None,
                heights=getattr(env, "KIND_HEIGHTS", {})))
        obs, *_ = env.step(team(env, obs))
    n = len(rows["images"])
    return {
        "images": np.stack(rows["images"]),
        "camera_valid": np.stack(rows["camera_valid"]),
        "intrinsics": np.ascontiguousarray(np.broadcast_to(intrinsics, (n, cams, 3, 3))),
        "rotations": np.ascontiguousarray(np.broadcast_to(rotations, (n, cams, 3, 3))),
        **{f"target_{f}": np.stack(rows[f"target_{f}"]) for f in TARGET_FRAMES},
        "reference_agent": np.array(rows["reference_agent"], dtype=np.int64),
        "agent_poses": np.stack(rows["agent_poses"]),
        "seed": np.full(n, episode_seed, dtype=np.int64),
        "episode": np.full(n, episode, dtype=np.int64),
        "step": np.arange(n, dtype=np.int64),
        **{f"visible_{f}": np.stack(rows[f"visible_{f}"]) for f in sensors},
    }


def _flush(out, manifest, buffered: list, compresslevel: int) -> None:
    """Write the buffered episodes as the next shard, then the manifest that lists it."""
    arrays = {k: np.concatenate([ep[k] for ep in buffered]) for k in buffered[0]}
    arrays["env"] = np.array(manifest["env"])
    arrays["schema_version"] = np.array(manifest["schema_version"], dtype=np.int64)
    name = shard_name(len(manifest["shards"]))
    written = write_shard(os.path.join(out, name), arrays, compresslevel=compresslevel)
    episodes = [int(ep["episode"][0]) for ep in buffered]
    lengths = [int(len(ep["episode"])) for ep in buffered]
    manifest["shards"].append({"file": name, "samples": sum(lengths), "episodes": episodes,
                               "episode_lengths": lengths, **written})
    manifest["episodes_recorded"] += len(buffered)
    manifest["samples"] += sum(lengths)
    manifest["complete"] = manifest["episodes_recorded"] >= manifest["episodes_requested"]
    write_manifest(out, manifest)


def _prepare_directory(out: str, resume: bool, fresh: dict) -> dict:
    """The manifest to continue: ``fresh`` for a new recording, the one on disk when resuming.
    Leftovers of an interrupted run (temporary files, a shard the manifest does not list) are
    removed."""
    entries = os.listdir(out) if os.path.isdir(out) else []
    if os.path.exists(out) and not os.path.isdir(out):
        raise DatasetError(f"{out} exists and is not a directory")
    if not resume:
        if entries:
            raise DatasetError(f"{out} is not empty ({len(entries)} entries, e.g. "
                               f"{sorted(entries)[0]!r}); pass resume=True (hevbook collect "
                               f"--resume) to continue the recording there, or choose a new "
                               f"directory")
        os.makedirs(out, exist_ok=True)
        write_manifest(out, fresh)
        return fresh
    if not entries:
        os.makedirs(out, exist_ok=True)
        write_manifest(out, fresh)
        return fresh
    if MANIFEST_NAME not in entries:
        raise DatasetError(f"cannot resume in {out}: it is not empty and holds no "
                           f"{MANIFEST_NAME}")
    manifest = read_manifest(out)
    fresh_cmp = {k: _plain(fresh[k]) for k in _RESUME_FIELDS}
    for key in _RESUME_FIELDS:
        had, want = _plain(manifest.get(key)), fresh_cmp[key]
        if had != want:
            if isinstance(had, dict) and isinstance(want, dict):  # name only what differs
                diff = sorted(k for k in set(had) | set(want) if had.get(k) != want.get(k))
                had, want = ({k: d.get(k) for k in diff} for d in (had, want))
            raise DatasetError(f"cannot resume in {out}: it was recorded with {key} {had!r}, "
                               f"this run asks for {want!r}")
    if manifest["episodes_recorded"] > fresh["episodes_requested"]:
        raise DatasetError(f"cannot resume in {out}: it already holds "
                           f"{manifest['episodes_recorded']} episodes, more than the "
                           f"{fresh['episodes_requested']} asked for")
    listed = {s["file"] for s in manifest["shards"]}
    for name in entries:
        stray_shard = name.startswith("shard-") and name.endswith(".npz") and name not in listed
        if name.startswith(TEMP_PREFIX) or stray_shard:
            os.remove(os.path.join(out, name))
    for shard in manifest["shards"]:
        path = os.path.join(out, shard["file"])
        if not os.path.isfile(path) or os.path.getsize(path) != shard["bytes"]:
            raise DatasetError(f"cannot resume in {out}: {path} is missing or has the wrong "
                               f"size; the dataset is damaged")
    manifest["episodes_requested"] = fresh["episodes_requested"]
    manifest["complete"] = manifest["episodes_recorded"] >= manifest["episodes_requested"]
    write_manifest(out, manifest)
    return manifest


def record_dataset(env_name: str, episodes: int, out: str, policy="heuristic", seed: int = 0,
                   resume: bool = False, samples_per_shard: int = DEFAULT_SAMPLES_PER_SHARD,
                   image_size: tuple[int, int] | None = None, env_options: dict | None = None,
                   frame: str = "world", progress: bool = True,
                   rig_factory: Callable | None = None, renderer_factory: Callable | None = None,
                   compresslevel: int = 6, episode_steps: int | None = None,
                   visibility: bool = False, visibility_range: float | None = None,
                   visibility_occlusion: bool = False) -> dict:
    """Record a perception dataset of ``episodes`` episodes into directory ``out``.

    Args:
        env_name: ``"push_block"``, ``"dungeon_escape"`` or ``"planar_construction"``.
        episodes: how many episodes the dataset holds when done.
        out: the dataset directory (made if missing; must be empty unless ``resume``).
        policy: ``"heuristic"`` (the env's scripted team), ``"random"``, or a callable
            ``policy(env, observations) -> actions``. A callable is shared by all episodes, so
            for an exact resume it must act the same given the same episode.
        seed: episode ``e`` is reset with ``seed + e``.
        resume: continue the recording in ``out`` after its last complete shard (an empty or
            missing ``out`` starts a new one); the result equals an uninterrupted recording.
        samples_per_shard: a shard closes at the first episode end at or after this many samples.
        image_size: ``(width, height)`` of the camera images; ``None``: the profile's.
        env_options: options of the env (``make_env`` keywords), e.g. ``{"max_steps": 200}``.
        frame: the frame of the team's controller (``"world"``, ``"ego"``, ``"ego_forward"``);
            the samples hold the ground truth in all three frames whatever this is.
        progress: show a progress bar (tqdm, on stderr).
        rig_factory: ``rig_factory(env, image_size) -> rig``; default
            :meth:`hevbook.render.camera.CameraRig.for_env`.
        renderer_factory: ``renderer_factory(env, rig) -> renderer`` with
            ``render_agent(i) -> (cameras_per_agent, H, W, 3) uint8`` (and, when it has it,
            ``render_all() -> {agent name: images}`` of the live agents, used instead), made
            after each reset; default :class:`hevbook.render.raster.SceneRenderer`.
        compresslevel: deflate level of the shards (0 to 9).
        episode_steps: record only the first so many decisions of each episode (short episodes
            with layouts drawn afresh at every reset); ``None``: every decision. The env's own
            options, ``max_steps`` among them, are not changed.
        visibility: also store each sample's per-cell visibility masks, one per frame
            (:func:`hevbook.data.visibility.visible_cells`; no occlusion unless asked).
        visibility_range: with ``visibility``, the farthest floor distance from a camera that
            counts as seen, in metres; ``None``: no limit.
        visibility_occlusion: with ``visibility``, a cell also needs a clear line of sight past
            the scene's walls and objects (their footprints as prisms of ``env.KIND_HEIGHTS``).

    Returns:
        The manifest (as written to ``out/manifest.json``).

    Raises:
        ValueError: a bad argument (an unknown env, policy or frame, a non-positive count, ...).
        DatasetError: ``out`` is not empty and ``resume`` is False, or the recording in ``out``
            was made with other settings or is damaged.
    """
    from ..envs import make_env
    from ..profiles import get_profile

    _check_arguments(env_name, episodes, policy, seed, samples_per_shard, image_size,
                     env_options, frame)
    if not _is_int(compresslevel) or not 0 <= compresslevel <= 9:
        raise ValueError(f"compresslevel must be an integer in [0, 9], got {compresslevel!r}")
    if episode_steps is not None and (not _is_int(episode_steps) or episode_steps < 1):
        raise ValueError(f"episode_steps must be a positive integer or None, got "
                         f"{episode_steps!r}")
    if not isinstance(visibility, bool):
        raise ValueError(f"visibility must be True or False, got {visibility!r}")
    if visibility_range is not None and (isinstance(visibility_range, bool) or not isinstance(
            visibility_range, (int, float)) or not visibility_range > 0):
        raise ValueError(f"visibility_range must be a positive number of metres or None, got "
                         f"{visibility_range!r}")
    if not isinstance(visibility_occlusion, bool):
        raise ValueError(f"visibility_occlusion must be True or False, got "
                         f"{visibility_occlusion!r}")
    if (visibility_range is not None or visibility_occlusion) and not visibility:
        raise ValueError("visibility_range or visibility_occlusion is given but visibility is "
                         "False; pass visibility=True to record the masks")
    out = os.fspath(out)
    env = make_env(env_name, frame=frame, **(env_options or {}))
    size = tuple(int(v) for v in (image_size or get_profile().image_size))
    rig = (rig_factory or _default_rig)(env, size)
    make_renderer = renderer_factory or _default_renderer
    fresh = _describe(env, env_name, frame, policy, seed, samples_per_shard, episodes, rig,
                      size, None if episode_steps is None else int(episode_steps),
                      {"max_range": None if visibility_range is None else float(visibility_range),
                       "occlusion": visibility_occlusion} if visibility else None)
    manifest = _prepare_directory(out, resume, fresh)
    start = manifest["episodes_recorded"]

    from tqdm import tqdm  # the plain bar: tqdm.auto warns in notebooks without ipywidgets
    bar = tqdm(total=episodes, initial=start, unit="episode", disable=not progress,
               desc=f"collect {env_name}", file=sys.stderr, dynamic_ncols=True)
    buffered, buffered_samples = [], 0
    try:
        for e in range(start, episodes):
            buffered.append(_record_episode(env, manifest, e, seed + e, policy, rig,
                                            make_renderer))
            buffered_samples += len(buffered[-1]["step"])
            bar.update(1)
            bar.set_postfix(samples=manifest["samples"] + buffered_samples,
                            shards=len(manifest["shards"]), refresh=False)
            if buffered_samples >= samples_per_shard or e == episodes - 1:
                _flush(out, manifest, buffered, compresslevel)
                buffered, buffered_samples = [], 0
    finally:
        bar.close()
        env.close()
    return manifest
