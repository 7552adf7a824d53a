"""Benchmarks: ``hevbook bench NAME`` (a measurement, never a timed test).

Machines differ and are noisy, so every figure is printed beside a peer measured in the same run
and the target is the ratio. ``envs`` steps every env in every frame with random actions (the
observations of all live agents included, one process, one thread) beside the PettingZoo peer
mpe2 ``simple_spread`` (3 agents, Parallel API) when mpe2 is installed.

``render`` times the camera renderer
(:class:`hevbook.render.SceneRenderer <hevbook.render.raster.SceneRenderer>`) on the states of a
random-action rollout of every env, pinned to one core: every camera of every live agent at the
book's image size, and one image at the paper's 480 x 224. Its targets are absolute times on one
core (image sizes: :ref:`design notes <design-cameras>`): a six-camera rig at the book size in 5 ms,
one paper-size
image in 3 ms.

``all`` runs every benchmark of the registry :data:`BENCHMARKS` in one go and writes one JSON
file: the machine it ran on (CPU, cores, torch threads, versions), the date, the command and
the commit, and each benchmark's result as ``hevbook bench NAME`` would write it.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .provenance import machine_info, run_machine_info

#: targets of ``bench envs``: the ratio to mpe2's rate to reach in every frame.
ENV_TARGETS = {"push_block": 2.5, "dungeon_escape": 2.5, "planar_construction": 1.0}
#: floors of ``bench envs``: the least ratio to mpe2's rate that is acceptable in any frame.
ENV_FLOORS = {"push_block": 1.5, "dungeon_escape": 1.5, "planar_construction": 0.5}
#: options of the benchmarked envs (the paper's defaults), with Planar Construction at its
#: largest, 16 pucks, so the figure is the worst case.
BENCH_OPTIONS = {"planar_construction": {"min_pucks": 16, "max_pucks": 16}}


def _steps_per_second(make, steps: int, repeats: int, seed: int = 0) -> float:
    """Best-of-``repeats`` env steps per second of random actions, resets included."""
    best = 0.0
    for rep in range(repeats):
        env = make()
        obs, _ = env.reset(seed=seed + rep)
        rng = np.random.default_rng(seed + rep)
        spaces = {a: env.action_space(a) for a in env.possible_agents}
        space = spaces[env.possible_agents[0]]
        if hasattr(space, "nvec"):
            pool = [rng.integers(0, space.nvec) for _ in range(256)]
        else:
            pool = [int(x) for x in rng.integers(0, space.n, size=256)]
        start = time.perf_counter()
        for t in range(steps):
            if not env.agents:
                env.reset(seed=seed + rep + t + 1)
            env.step({a: pool[(t * 7 + i) % 256] for i, a in enumerate(env.agents)})
        best = max(best, steps / (time.perf_counter() - start))
        env.close()
    return best


def bench_envs(steps: int, repeats: int = 3, envs=None, frames=None, progress=True) -> dict:
    """Env steps per second for each env and frame, with mpe2's ``simple_spread`` beside them.

    Args:
        steps: random-action env steps per measurement.
        repeats: measurements per env and frame; the best is kept.
        envs: env names to measure (default: all).
        frames: frames to measure (default: all).
        progress: print a line per measurement.

    Returns:
        ``{"machine": ..., "grid_kernels": {"seconds", "from_cache"} (the compiled grid
        kernels' start, see :func:`hevbook.sensors.raster_kernels.warm_up`), "peer": {"name",
        "steps_per_s"} or None, "rows": [{"env", "frame", "agents", "steps_per_s", "ratio",
        "target", "floor"}]}``.

    Raises:
        ValueError: for an unknown env or frame.
    """
    import hevbook

    envs = list(envs or hevbook.ENV_NAMES)
    frames = list(frames or hevbook.FRAMES)
    for name in envs:
        if name not in hevbook.ENV_NAMES:
            raise ValueError(f"unknown env {name!r}; allowed: {list(hevbook.ENV_NAMES)}")
    for frame in frames:
        if frame not in hevbook.FRAMES:
            raise ValueError(f"unknown frame {frame!r}; allowed: {list(hevbook.FRAMES)}")
    try:
        from mpe2 import simple_spread_v3
    except ImportError:
        simple_spread_v3 = None

    def measure_peer():
        return _steps_per_second(lambda: simple_spread_v3.parallel_env(N=3, max_cycles=25),
                                 steps, repeats)

    from .sensors.raster_kernels import warm_up

    # The compiled grid kernels are loaded from numba's cache (compiled in a first process)
    # before anything is timed; that start is reported on its own.
    kernels = warm_up()
    if progress:
        how = "loaded from numba's cache" if kernels["from_cache"] else "compiled"
        print(f"grid kernels {how} in {kernels['seconds']:.2f} s", flush=True)
    peer = None
    if simple_spread_v3 is not None:
        # measured before and after the envs; the faster figure is kept (the conservative
        # ratio on a machine whose load changes during the run)
        peer = {"name": "mpe2 simple_spread_v3 (N=3)", "steps_per_s_runs": [measure_peer()]}
        if progress:
            print(f"{'mpe2 simple_spread':<22} {'':<12} {peer['steps_per_s_runs'][0]:>10.0f} "
                  f"steps/s", flush=True)
    rows = []
    for name in envs:
        for frame in frames:
            options = BENCH_OPTIONS.get(name, {})
            rate = _steps_per_second(lambda: hevbook.make_env(name, frame=frame, **options),
                                     steps, repeats)
            n_agents = hevbook.make_env(name).n_agents
            rows.append({"env": name, "frame": frame, "agents": n_agents, "options": options,
                         "steps_per_s": rate, "target": ENV_TARGETS.get(name),
                         "floor": ENV_FLOORS.get(name)})
            if progress:
                print(f"{name:<22} {frame:<12} {rate:>10.0f} steps/s", flush=True)
    if peer is not None:
        peer["steps_per_s_runs"].append(measure_peer())
        peer["steps_per_s"] = max(peer["steps_per_s_runs"])
    for row in rows:
        row["ratio"] = row["steps_per_s"] / peer["steps_per_s"] if peer else None
    if progress and peer is not None:
        runs = ", ".join(f"{r:.0f}" for r in peer["steps_per_s_runs"])
        print(f"\nmpe2 simple_spread: {peer['steps_per_s']:.0f} steps/s (best of {runs})")
        for row in rows:
            flag = ("ok" if row["ratio"] >= row["target"] else
                    "below target" if row["ratio"] >= row["floor"] else "below the floor")
            print(f"{row['env']:<22} {row['frame']:<12} {row['steps_per_s']:>10.0f} steps/s  "
                  f"{row['ratio']:.2f}x mpe2 (target {row['target']}x, floor {row['floor']}x: "
                  f"{flag})", flush=True)
    return {"benchmark": "envs", "steps": steps, "repeats": repeats, "machine": machine_info(),
            "grid_kernels": kernels, "peer": peer, "rows": rows}


#: targets of ``bench render``: milliseconds on one core.
RENDER_TARGETS_MS = {"rig_6_cameras_book": 5.0, "image_paper": 3.0}
#: the paper's image size (:ref:`design notes <design-cameras>`)
PAPER_IMAGE_SIZE = (480, 224)


def _pin_to_one_core():
    """Pin this process to one CPU (where the OS allows it); returns how to undo it."""
    if not hasattr(os, "sched_setaffinity"):
        return lambda: None
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(before)})
    return lambda: os.sched_setaffinity(0, before)


def _render_row(name: str, frames: int, repeats: int, book_size, seed: int = 0) -> dict:
    import hevbook
    from .render import CameraRig, SceneRenderer
    from .render.raster import render_scene

    options = BENCH_OPTIONS.get(name, {})
    best_frame = best_paper = math.inf
    n_images = 0
    for rep in range(repeats):
        env = hevbook.make_env(name, **options)
        env.reset(seed=seed + rep)
        rng = np.random.default_rng(seed + rep)
        renderer = SceneRenderer(env, CameraRig.for_env(env, book_size))
        paper_rig = CameraRig.for_env(env, PAPER_IMAGE_SIZE)
        frame_time = paper_time = 0.0
        images = rendered = 0
        for t in range(frames):
            if not env.agents:
                env.reset(seed=seed + rep + t + 1)
            env.step({a: _random_action(env, a, rng) for a in env.agents})
            if not env.agents:
                continue
            start = time.perf_counter()
            out = renderer.render_all()
            frame_time += time.perf_counter() - start
            images += sum(len(v) for v in out.values())
            rendered += 1
            i = env.agent_name_mapping[env.agents[0]]
            start = time.perf_counter()
            R_wc, t_wc = paper_rig.world_to_camera(env.agent_poses()[i])
            render_scene(renderer.scene(), paper_rig.camera, R_wc[0], t_wc[0], exclude_agent=i)
            paper_time += time.perf_counter() - start
        n_frames = max(rendered, 1)
        best_frame = min(best_frame, frame_time / n_frames)
        best_paper = min(best_paper, paper_time / n_frames)
        n_images = images / n_frames
        env.close()
    frame_ms, paper_ms = 1e3 * best_frame, 1e3 * best_paper
    rig_6_ms = frame_ms * 6 / n_images
    return {"env": name, "options": options, "images_per_frame": n_images,
            "book_size": list(book_size), "frame_ms": frame_ms, "frames_per_s": 1e3 / frame_ms,
            "images_per_s_book": n_images * 1e3 / frame_ms, "rig_6_cameras_ms": rig_6_ms,
            "target_rig_6_cameras_ms": RENDER_TARGETS_MS["rig_6_cameras_book"],
            "paper_size": list(PAPER_IMAGE_SIZE), "image_paper_ms": paper_ms,
            "images_per_s_paper": 1e3 / paper_ms,
            "target_image_paper_ms": RENDER_TARGETS_MS["image_paper"]}


def _random_action(env, agent, rng):
    space = env.action_space(agent)
    if hasattr(space, "nvec"):
        return rng.integers(0, space.nvec)
    return int(rng.integers(space.n))


def bench_render(frames: int = 100, repeats: int = 3, envs=None, progress=True) -> dict:
    """Camera images per second of every env, on one core.

    For each env, ``frames`` states of a random rollout are rendered: all cameras of all live
    agents at the profile's image size (the full-rig frame, scene building included), and one
    480 x 224 image (its scene built too). The best mean of ``repeats`` runs is kept.

    Args:
        frames: states rendered per env.
        repeats: runs per env; the best mean is kept.
        envs: env names to measure (default: all).
        progress: print a line per env.

    Returns:
        ``{"benchmark": "render", "machine": ..., "targets_ms": ..., "rows": [{"env",
        "images_per_frame", "frame_ms", "frames_per_s", "images_per_s_book",
        "rig_6_cameras_ms", "image_paper_ms", "images_per_s_paper", ...}]}``.

    Raises:
        ValueError: for an unknown env or a ``frames`` that is not a positive integer.
    """
    import cv2

    import hevbook
    from .profiles import get_profile

    envs = list(envs or hevbook.ENV_NAMES)
    for name in envs:
        if name not in hevbook.ENV_NAMES:
            raise ValueError(f"unknown env {name!r}; allowed: {list(hevbook.ENV_NAMES)}")
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be a positive integer, got {frames!r}")
    book_size = get_profile().image_size
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    unpin = _pin_to_one_core()
    rows = []
    try:
        for name in envs:
            row = _render_row(name, frames, repeats, book_size)
            rows.append(row)
            if progress:
                ok6 = "ok" if row["rig_6_cameras_ms"] <= row["target_rig_6_cameras_ms"] \
                    else "above target"
                okp = "ok" if row["image_paper_ms"] <= row["target_image_paper_ms"] \
                    else "above target"
                print(f"{name:<22} rig {row['images_per_frame']:.0f} images "
                      f"{book_size[0]}x{book_size[1]}: {row['frame_ms']:6.2f} ms/frame "
                      f"{row['frames_per_s']:6.0f} frames/s {row['images_per_s_book']:7.0f} "
                      f"images/s; 6 cameras {row['rig_6_cameras_ms']:.2f} ms (target <= "
                      f"{row['target_rig_6_cameras_ms']:g} ms: {ok6})", flush=True)
                print(f"{'':<22} one 480x224 image: {row['image_paper_ms']:6.2f} ms "
                      f"{row['images_per_s_paper']:6.0f} images/s (target <= "
                      f"{row['target_image_paper_ms']:g} ms: {okp})", flush=True)
    finally:
        unpin()
        cv2.setNumThreads(threads)
    return {"benchmark": "render", "frames": frames, "repeats": repeats, "cores_used": 1,
            "machine": machine_info(), "targets_ms": dict(RENDER_TARGETS_MS), "rows": rows}


# ---------------------------------------------------------------------------------------------
# Every benchmark at once: ``hevbook bench all``


@dataclass(frozen=True)
class Benchmark:
    """One benchmark of the registry :data:`BENCHMARKS` (what ``hevbook bench all`` runs).

    Attributes:
        name: the verb's argument, ``hevbook bench NAME``.
        run: ``run(steps, repeats, envs, frames, progress) -> dict``, the result written to
            JSON; ``steps=None`` means the benchmark's own default size.
        summary: one line saying what is measured and against what.
        steps_help: what ``--steps`` counts in this benchmark.
        requires: modules the benchmark cannot run without (it is skipped, with the reason
            recorded, where one is missing).
    """

    name: str
    run: Callable[..., dict]
    summary: str
    steps_help: str = "steps"
    requires: tuple[str, ...] = ()


def _run_envs(steps, repeats, envs, frames, progress):
    from .profiles import get_profile

    steps = get_profile().bench_steps if steps is None else steps
    return bench_envs(steps=steps, repeats=repeats, envs=envs, frames=frames,
                      progress=progress)


def _run_render(steps, repeats, envs, frames, progress):
    return bench_render(frames=100 if steps is None else steps, repeats=repeats, envs=envs,
                        progress=progress)


#: every benchmark of the project, in the order ``hevbook bench all`` runs them; a new one
#: joins with :func:`register`.
BENCHMARKS: dict[str, Benchmark] = {}


def register(benchmark: Benchmark) -> Benchmark:
    """Add a benchmark to :data:`BENCHMARKS` (and so to ``hevbook bench all``).

    Args:
        benchmark: the entry; its name must be new and must not be ``all``.

    Returns:
        the same entry.

    Raises:
        ValueError: for a name already registered, or ``all``.
    """
    if benchmark.name == "all" or benchmark.name in BENCHMARKS:
        raise ValueError(f"benchmark name {benchmark.name!r} is taken; registered: "
                         f"{list(BENCHMARKS)}")
    BENCHMARKS[benchmark.name] = benchmark
    return benchmark


register(Benchmark("envs", _run_envs, "env steps per second of every env and frame beside "
                   "mpe2 simple_spread, one process", "env steps per measurement "
                   "(default: the profile's bench_steps)"))
register(Benchmark("render", _run_render, "camera images per second of every env on one "
                   "core, against absolute times", "rendered states per measurement "
                   "(default 100)", requires=("cv2",)))


def _run_perception(steps, repeats, envs, frames, progress):
    from .perception.benchmark import bench_perception
    return bench_perception(steps=steps, repeats=repeats, progress=progress)


register(Benchmark("perception", _run_perception, "HEV-CVT parameters, training-step time at "
                   "batch 4 and inference samples per second at batch 1, CPU and paper scale, "
                   "2 threads", "timed training steps at CPU scale (default 20; a fifth of "
                   "them at paper scale)", requires=("torch", "efficientnet_pytorch")))


def _run_train(steps, repeats, envs, frames, progress):
    from .marl.benchmark import bench_train

    # a smoke-test size (fewer than 1,000 agent steps) shrinks the rollout too
    small = {} if steps is None or steps >= 1000 else dict(n_envs=2, horizon=16, minibatch=64)
    return bench_train(agent_steps=steps, env=(envs or ["push_block"])[0],
                       frame=(frames or ["world"])[0], progress=progress, **small)


register(Benchmark("train", _run_train, "agent steps per second of MA-POCA beside the SB3 PPO "
                   "baseline on the same env, encoder and rollout sizes, 2 threads",
                   "agent steps per measurement (default: three rollouts of 32 env copies x "
                   "64 decisions; below 1,000 the rollouts shrink to 2 x 16, a smoke test)",
                   requires=("torch", "stable_baselines3")))


def bench_all(steps: int | None = None, repeats: int = 3, envs=None, frames=None,
              names=None, progress: bool = True) -> dict:
    """Run every registered benchmark (or those in ``names``) one after the other.

    Args:
        steps: the size of each benchmark's measurements (what it counts is the
            ``steps_help`` of each one's :class:`Benchmark`); ``None`` for each one's default.
        repeats: measurements per row; the best is kept.
        envs: only these envs (default all).
        frames: only these frames, where a benchmark has frames (default all).
        names: only these benchmarks, in registry order (default all of :data:`BENCHMARKS`).
        progress: print each benchmark's lines as it runs.

    Returns:
        ``{"benchmark": "all", "format": 1, "machine": ..., "date": ..., "benchmarks":
        {name: result of that benchmark (with its own "machine" and "seconds")}, "skipped":
        {name: reason}}``; ``"command"`` and ``"commit"`` are the caller's to add.

    Raises:
        ValueError: for an unknown benchmark name or bad sizes.
    """
    names = list(BENCHMARKS) if names is None else list(names)
    for name in names:
        if name not in BENCHMARKS:
            raise ValueError(f"unknown benchmark {name!r}; allowed: {list(BENCHMARKS)}")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int)
                              or steps < 1):
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    machine = run_machine_info()
    result = {"benchmark": "all", "format": 1, "machine": machine, "date": machine["date"],
              "steps": steps, "repeats": repeats, "benchmarks": {}, "skipped": {}}
    import importlib.util

    for name in (n for n in BENCHMARKS if n in names):
        entry = BENCHMARKS[name]
        missing = [m for m in entry.requires if importlib.util.find_spec(m) is None]
        if missing:
            result["skipped"][name] = f"not installed: {', '.join(missing)}"
            if progress:
                print(f"== bench {name}: skipped ({result['skipped'][name]})", flush=True)
            continue
        if progress:
            print(f"== bench {name}: {entry.summary}", flush=True)
        start = time.perf_counter()
        out = entry.run(steps, repeats, envs, frames, progress)
        out["seconds"] = time.perf_counter() - start
        result["benchmarks"][name] = out
    return result
