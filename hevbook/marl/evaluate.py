"""Evaluating teams on fixed seeds: trained runs beside the three baselines
(:ref:`design notes <design-reporting>`).

Every policy of a comparison plays the same evaluation episodes (seeds ``seed, seed + 1, ...``;
the default :data:`EVAL_SEED` lies far from the small seeds of the chapters, and training resets
draw their seeds from ``numpy.random.SeedSequence``, so training never sees an evaluation layout
except by a one-in-four-billion chance). Per policy we report the success rate, the episode
length with timeouts counted at the limit, the paper-style mean +- sd over successful episodes
(also in the paper's unit, physics steps / 10), the return, and for Push Block the blocks
delivered. Across training seeds, :func:`summarize_runs` gives the interquartile mean with a 95 %
stratified-bootstrap interval, and :func:`improvement` (the probability of improvement of
:mod:`hevbook.marl.stats`) compares two groups.

The baselines (:func:`baseline_policies`): uniformly random actions; the constant policy (every
agent pushes towards the goal, always), where the env has one; the scripted heuristic.
"""

from __future__ import annotations

import json
import os
from typing import Callable, Sequence

import numpy as np

from ..envs.heuristics import CONSTANT_POLICIES, constant_policy, heuristic_policy
from ..envs.rollout import RandomPolicy
from ..sim.world import SUBSTEPS
from .stats import episode_summary, probability_of_improvement, stratified_bootstrap_ci

#: the first evaluation seed of ``hevbook evaluate``.
EVAL_SEED = 1_000_000
#: decisions per unit of the paper's episode length: its unit is physics steps / 10 and a
#: decision is SUBSTEPS physics steps, so 10 / SUBSTEPS = 2 decisions make one unit.
PAPER_UNIT = 10 / SUBSTEPS


def baseline_policies(env_name: str) -> dict[str, Callable[[int], Callable]]:
    """The baselines of an env, each as ``make(seed) -> policy``.

    Args:
        env_name: an hevbook env name.

    Returns:
        ``{"random": ..., "constant": ... (Push Block), "heuristic": ...}``.
    """
    out = {"random": lambda seed: RandomPolicy(seed)}
    if env_name in CONSTANT_POLICIES:
        out["constant"] = lambda seed: constant_policy(env_name)
    out["heuristic"] = lambda seed: heuristic_policy(env_name)
    return out


def play_episodes(env, make_policy: Callable[[int], Callable], seeds: Sequence[int]) -> dict:
    """Play one episode per seed and keep every episode's figures.

    Args:
        env: an hevbook env.
        make_policy: ``make(seed) -> policy``; called once per episode, so a policy with memory
            or a sampling stream starts afresh, the same way for the same seed.
        seeds: the episodes' seeds.

    Returns:
        ``{"seeds", "length", "success", "return", "delivered"}``: one list entry per episode.
    """
    out = {"seeds": [], "length": [], "success": [], "return": [], "delivered": []}
    for seed in seeds:
        seed = int(seed)
        policy = make_policy(seed)
        obs, _ = env.reset(seed=seed)
        total, length, delivered = 0.0, 0, 0
        while env.agents:
            obs, _, _, _, infos = env.step(policy(env, obs))
            info = next(iter(infos.values()))
            total += info["group_reward"]
            delivered += env.count_deliveries(info["events"])
            length += 1
        out["seeds"].append(seed)
        out["length"].append(length)
        out["success"].append(bool(env.success))
        out["return"].append(float(total))
        out["delivered"].append(int(delivered))
    return out


def summarize_episodes(episodes: dict, limit: int) -> dict:
    """The figures of one policy over its evaluation episodes.

    Args:
        episodes: from :func:`play_episodes`.
        limit: the env's step limit (timeouts count at it).

    Returns:
        :func:`~hevbook.marl.stats.episode_summary` in decisions, ``paper_mean`` /
        ``paper_sd`` also in the paper's unit (``paper_unit_mean``, ``paper_unit_sd``), and the
        mean ``return`` and ``delivered``.
    """
    summary = episode_summary(episodes["length"], episodes["success"], limit)
    paper = episode_summary(episodes["length"], episodes["success"], limit, unit=PAPER_UNIT)
    summary["paper_unit_mean"], summary["paper_unit_sd"] = paper["paper_mean"], paper["paper_sd"]
    summary["return"] = float(np.mean(episodes["return"]))
    summary["delivered"] = float(np.mean(episodes["delivered"]))
    return summary


def evaluate_policy_factory(env, make_policy, episodes: int, seed: int = EVAL_SEED) -> dict:
    """Play ``episodes`` evaluation episodes and summarise them.

    Args:
        env: an hevbook env.
        make_policy: ``make(seed) -> policy``.
        episodes: how many (seeds ``seed .. seed + episodes - 1``).
        seed: the first seed.

    Returns:
        ``{"summary": ..., "episodes": ...}``.

    Raises:
        ValueError: for fewer than one episode or a negative seed.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed!r}")
    played = play_episodes(env, make_policy, range(seed, seed + int(episodes)))
    return {"summary": summarize_episodes(played, env.max_steps), "episodes": played}


def load_team(run_dir: str, deterministic: bool = False):
    """The trained team of a run directory (MA-POCA or the SB3 PPO baseline).

    Args:
        run_dir: a directory written by ``hevbook train``.
        deterministic: act greedily instead of sampling.

    Returns:
        ``(make_policy, env_spec)``: ``make(seed) -> policy`` and
        ``{"trainer", "env", "frame", "preset", "env_options"}``.

    Raises:
        FileNotFoundError: not a run directory with a checkpoint.
    """
    with open(os.path.join(run_dir, "config.json")) as f:
        raw = json.load(f)
    if "embed" in raw:  # MA-POCA
        from .poca import POCAPolicy, load_actor

        config, actor = load_actor(run_dir)
        policy = POCAPolicy(actor, deterministic=deterministic)

        def make(seed, policy=policy):
            policy.generator.manual_seed(int(seed))
            return policy

        spec = {"trainer": "poca", "env": config.env, "frame": config.frame,
                "preset": config.stages()[-1], "env_options": config.env_options}
        return make, spec
    from .ppo_sb3 import SB3TeamPolicy

    team = SB3TeamPolicy(run_dir, deterministic=deterministic)
    spec = {"trainer": "sb3_ppo", "env": raw["env"], "frame": raw["frame"],
            "preset": raw.get("preset"), "env_options": raw.get("env_options", {})}
    return (lambda seed: team), spec


def evaluate_runs(run_dirs: Sequence[str], episodes: int, seed: int = EVAL_SEED,
                  baselines: bool = True, deterministic: bool = False,
                  progress: bool = False) -> dict:
    """Evaluate trained runs of one (env, frame, preset) and, optionally, the baselines.

    Args:
        run_dirs: run directories of the same env, frame and preset (one per training seed).
        episodes: evaluation episodes per policy.
        seed: the first evaluation seed (the same for every policy).
        baselines: also evaluate random, constant (where defined) and heuristic teams.
        deterministic: trained teams act greedily instead of sampling.
        progress: print a line per policy.

    Returns:
        ``{"env", "frame", "preset", "episodes", "seed", "runs": {dir: result},
        "baselines": {name: result}, "across_runs": summarize_runs(...)}``.

    Raises:
        ValueError: no runs, or runs of different envs, frames or presets.
    """
    import hevbook

    if not run_dirs:
        raise ValueError("evaluate needs at least one run directory")
    teams = [load_team(d, deterministic) for d in run_dirs]
    specs = {(s["env"], s["frame"], s["preset"], json.dumps(s["env_options"], sort_keys=True))
             for _, s in teams}
    if len(specs) != 1:
        raise ValueError(f"runs of different envs, frames or presets cannot be pooled: "
                         f"{sorted(specs)}")
    spec = teams[0][1]
    env = hevbook.make_env(spec["env"], frame=spec["frame"], preset=spec["preset"],
                           **spec["env_options"])
    out = {"env": spec["env"], "frame": spec["frame"], "preset": spec["preset"],
           "env_options": spec["env_options"], "episodes": episodes, "seed": seed,
           "limit": env.max_steps, "runs": {}, "baselines": {}}
    for d, (make, s) in zip(run_dirs, teams):
        out["runs"][d] = dict(evaluate_policy_factory(env, make, episodes, seed),
                              trainer=s["trainer"])
        if progress:
            _print_row(os.path.basename(os.path.normpath(d)), out["runs"][d]["summary"])
    if baselines:
        for name, make in baseline_policies(spec["env"]).items():
            out["baselines"][name] = evaluate_policy_factory(env, make, episodes, seed)
            if progress:
                _print_row(name, out["baselines"][name]["summary"])
    out["across_runs"] = summarize_runs([r["summary"] for r in out["runs"].values()])
    return out


def _print_row(name: str, s: dict) -> None:
    print(f"{name:<24} success {s['success_rate']:5.2f}  length {s['length_mean']:7.1f} "
          f"+- {s['length_sd']:5.1f}  paper-style {s['paper_mean']:7.1f} +- "
          f"{s['paper_sd']:5.1f}  return {s['return']:6.2f}  delivered {s['delivered']:5.2f}",
          flush=True)


def summarize_runs(summaries: Sequence[dict], keys=("success_rate", "length_mean", "return",
                                                    "delivered"), seed: int = 0) -> dict:
    """Across training runs: IQM and 95 % stratified-bootstrap interval of each figure.

    Args:
        summaries: one :func:`summarize_episodes` dict per run.
        keys: the figures to summarise.
        seed: seeds the bootstrap.

    Returns:
        ``{key: {"iqm", "low", "high", "runs": [...]}}``.
    """
    out = {}
    for key in keys:
        scores = np.array([s[key] for s in summaries], dtype=np.float64)
        estimate, low, high = stratified_bootstrap_ci([scores], seed=seed)
        out[key] = {"iqm": estimate, "low": low, "high": high, "runs": scores.tolist()}
    return out


def improvement(a: Sequence[dict], b: Sequence[dict], key: str = "length_mean",
                lower_is_better: bool = True) -> float:
    """P(a run of group ``a`` beats a run of group ``b``) on one figure.

    Args:
        a: per-run summaries of group a.
        b: per-run summaries of group b.
        key: the figure compared.
        lower_is_better: for episode length, shorter is better.

    Returns:
        The probability of improvement of ``a`` over ``b``.
    """
    x = np.array([s[key] for s in a], dtype=np.float64)
    y = np.array([s[key] for s in b], dtype=np.float64)
    if lower_is_better:
        x, y = -x, -y
    return probability_of_improvement([x], [y])

