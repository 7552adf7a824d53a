"""Run profiles and seeding: the one place that says how big things are.

Every chapter, test and command reads its sizes from a profile instead of literals, so the same
notebook runs in CI in seconds, in the built book in minutes, and at the paper's scale on a GPU.

=========  =====================================================================================
profile    meant for
=========  =====================================================================================
``ci``     the notebook tests: each chapter in at most 90 s on 2 CPU cores
``book``   the default: what the built book shows, at most 5 minutes a chapter on a laptop CPU
``paper``  the paper's scale, for a GPU machine; never run in CI
=========  =====================================================================================

The active profile is read from the ``HEVBOOK_PROFILE`` environment variable (default ``book``).
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass, fields

import numpy as np

PROFILE_ENV_VAR = "HEVBOOK_PROFILE"
DEFAULT_PROFILE = "book"


@dataclass(frozen=True)
class Profile:
    """Sizes that depend on how much compute a run may spend.

    Attributes:
        name: ``ci``, ``book`` or ``paper``.
        episodes: episodes per policy when a chapter compares policies (random, heuristic).
        soak_steps: random-action steps per env in soak checks.
        animation_steps: decisions shown in an episode animation.
        animation_stride: keep every n-th frame of an animation.
        bench_steps: env steps per measurement in ``hevbook bench envs``.
        image_size: ``(width, height)`` of the agents' camera images (the paper's 480 x 224 in
            ``paper``; the same 15:7 aspect, smaller, on a CPU).
        perception_episodes: episodes of the perception dataset a chapter records (Push Block,
            ``perception_episode_steps`` decisions each).
        perception_episode_steps: decisions per recorded episode (short episodes give more
            varied scenes for the same number of samples).
        perception_steps: optimiser steps of a perception training run in a chapter (and the
            default of ``hevbook train-perception --steps``).
        marl_steps: agent steps a chapter trains a team for, in front of the reader.
        perception_backbone: the HEV-CVT backbone: ``"cnn"`` on a CPU, EfficientNet-B4 at the
            paper's scale.
    """

    name: str
    episodes: int
    soak_steps: int
    animation_steps: int
    animation_stride: int
    bench_steps: int
    image_size: tuple[int, int]
    perception_episodes: int = 4
    perception_episode_steps: int = 80
    perception_steps: int = 20
    perception_backbone: str = "cnn"
    marl_steps: int = 8_192


PROFILES: dict[str, Profile] = {
    "ci": Profile("ci", episodes=2, soak_steps=300, animation_steps=40, animation_stride=4,
                  bench_steps=300, image_size=(120, 56), perception_episodes=4,
                  perception_episode_steps=80, perception_steps=20, marl_steps=8_192),
    # book: chapters 4 and 5 train live only what shows learning (about two minutes of MA-POCA,
    # 100 HEV-CVT steps), so that no cell takes over 150 s on two idle cores and a chapter at
    # most 5 minutes (.ci/cell_times.py reports a build's cell times); the long runs ship as
    # checkpoints in book/checkpoints.
    "book": Profile("book", episodes=10, soak_steps=2_000, animation_steps=160,
                    animation_stride=2, bench_steps=2_000, image_size=(120, 56),
                    perception_episodes=12, perception_episode_steps=80, perception_steps=100,
                    marl_steps=131_072),
    "paper": Profile("paper", episodes=100, soak_steps=20_000, animation_steps=400,
                     animation_stride=1, bench_steps=10_000, image_size=(480, 224),
                     perception_episodes=2_000, perception_episode_steps=80,
                     perception_steps=100_000, perception_backbone="efficientnet-b4",
                     marl_steps=15_000_000),
}


def get_profile(name: str | None = None) -> Profile:
    """Return the named profile, or the one ``HEVBOOK_PROFILE`` selects.

    Args:
        name: ``ci``, ``book`` or ``paper``; ``None`` reads the environment variable.

    Returns:
        The :class:`Profile`.

    Raises:
        ValueError: if the name is not one of the profiles.
    """
    if name is None:
        name = os.environ.get(PROFILE_ENV_VAR, DEFAULT_PROFILE)
    if name not in PROFILES:
        source = f" (from ${PROFILE_ENV_VAR})" if name == os.environ.get(PROFILE_ENV_VAR) else ""
        raise ValueError(f"unknown profile {name!r}{source}; allowed: {sorted(PROFILES)}")
    return PROFILES[name]


def profile_table() -> list[dict]:
    """All profiles as rows of a table (for the book's how-to-run page).

    Returns:
        One dict of field name -> value per profile, in the order of :data:`PROFILES`.
    """
    return [{f.name: getattr(p, f.name) for f in fields(p)} for p in PROFILES.values()]


def seed_everything(seed: int, envs=()) -> np.random.Generator:
    """Seed python's ``random``, numpy, torch (when installed) and the given envs.

    Args:
        seed: a non-negative integer.
        envs: PettingZoo envs to ``reset(seed=seed)``.

    Returns:
        A fresh ``numpy.random.Generator`` seeded with ``seed``, for code that wants its own stream.

    Raises:
        ValueError: if ``seed`` is not a non-negative integer.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    try:
        import torch
    except ImportError:  # torch is a dependency, but the envs do not need it
        pass
    else:
        torch.manual_seed(seed)
    for env in envs:
        env.reset(seed=seed)
    return np.random.default_rng(seed)
