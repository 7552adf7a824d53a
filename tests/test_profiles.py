"""Profiles and seeding."""

import random

import numpy as np
import pytest
import torch

import hevbook
from hevbook.profiles import PROFILES, get_profile, seed_everything


def test_profiles_grow_from_ci_to_paper():
    ci, book, paper = (PROFILES[n] for n in ("ci", "book", "paper"))
    for field in ("episodes", "soak_steps", "animation_steps", "bench_steps"):
        assert getattr(ci, field) <= getattr(book, field) <= getattr(paper, field), field
    assert paper.soak_steps >= 20_000


def test_profile_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("HEVBOOK_PROFILE", "ci")
    assert get_profile().name == "ci"
    monkeypatch.delenv("HEVBOOK_PROFILE")
    assert get_profile().name == "book"
    monkeypatch.setenv("HEVBOOK_PROFILE", "fast")
    with pytest.raises(ValueError, match=r"unknown profile 'fast' \(from \$HEVBOOK_PROFILE\); "
                                         r"allowed: \['book', 'ci', 'paper'\]"):
        get_profile()


def test_seed_everything_seeds_python_numpy_torch_and_envs():
    env = hevbook.make_env("push_block")
    draws = []
    for _ in range(2):
        rng = seed_everything(3, envs=[env])
        draws.append((random.random(), np.random.rand(), torch.rand(1).item(),
                      rng.random(), env.state().sum()))
    assert draws[0] == draws[1]
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        seed_everything(-1)
