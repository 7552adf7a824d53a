"""The baseline: independent PPO with parameters shared by all agents, on stable-baselines3.

This is the comparison the paper did not make: MA-POCA (:mod:`hevbook.marl.poca`) against the
plainest multi-agent learner that works, one PPO policy that every agent runs on its own
observation, trained as if each agent were an environment of its own. It reads like CleanRL's
``ppo_pettingzoo_ma_atari.py``: every hyperparameter lives in :class:`SB3PPOConfig`, which is
saved beside every checkpoint; the algorithm itself is ``stable_baselines3.PPO`` (clipped
surrogate, clipped value loss off, GAE, advantage normalisation, Adam), unchanged.

**Agents as sub-environments.** :class:`~hevbook.marl.agent_vec_env.AgentVecEnv` presents every
(copy, agent slot) pair of ``n_envs`` env copies to SB3 as one sub-environment, so SB3's one
policy is shared by all agents (its module says how removed agents and episode ends are
handled, and the bias that padding brings).

**Networks.** :class:`GridFeaturesExtractor` is :class:`hevbook.marl.networks.GridEncoder`, the
encoder MA-POCA uses, with the same sizes; then SB3's MLP heads (``pi`` and ``vf``, 2 x 256 by
default). ``normalize_images=False``: the grids are already floats in ``[0, 1]``.

Usage::

    from hevbook.marl.ppo_sb3 import SB3PPOConfig, SB3TeamPolicy, train_sb3_ppo
    from hevbook.envs.rollout import evaluate_policy

    config = SB3PPOConfig(env="push_block", frame="world", preset="small")
    train_sb3_ppo(config, total_steps=3_000_000, out_dir="runs/sb3_push_block")
    team = SB3TeamPolicy("runs/sb3_push_block")
    evaluate_policy(team.make_env(), team, seeds=range(100, 120))
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from ..data.format import write_atomic
from ..envs import ENVS, make_env
from ..sensors.grid import FRAMES
from .agent_vec_env import AgentVecEnv
from .networks import DEFAULT_CONV, GridEncoder

#: file names inside a run directory.
CONFIG_FILE = "config.json"
LOG_FILE = "log.csv"
CHECKPOINT_DIR = "checkpoints"
#: columns of the CSV log, one row per rollout.
LOG_COLUMNS = ("agent_steps", "env_steps", "episodes", "mean_return", "success_rate",
               "mean_length", "fps")
LR_SCHEDULES = ("constant", "linear")


# -- the network -----------------------------------------------------------------------------
class GridFeaturesExtractor(BaseFeaturesExtractor):
    """SB3 features extractor: :class:`~hevbook.marl.networks.GridEncoder`, MA-POCA's encoder.

    Args:
        observation_space: a ``Box`` of ``(channels, rows, cols)`` grids.
        hidden: width of the encoder's dense layer (the features).
        conv: ``(filters, kernel, stride)`` per convolution.
    """

    def __init__(self, observation_space: spaces.Box, hidden: int = 256,
                 conv: Sequence[Sequence[int]] = DEFAULT_CONV):
        super().__init__(observation_space, features_dim=int(hidden))
        self.encoder = GridEncoder(observation_space.shape, hidden=int(hidden),
                                   conv=[tuple(c) for c in conv])

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """Encode a batch of grids.

        Args:
            observations: float ``(batch, channels, rows, cols)`` in ``[0, 1]``.

        Returns:
            float ``(batch, hidden)``.
        """
        return self.encoder(observations)


# -- the configuration -----------------------------------------------------------------------
def _is_int(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, np.integer))


def _is_num(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, float, np.integer, np.floating)) \
        and math.isfinite(float(x))


@dataclass
class SB3PPOConfig:
    """Every hyperparameter of the SB3 PPO baseline; saved as JSON beside each checkpoint.

    The defaults are the book's recipe for its Push Block preset on 2 CPU cores: lr 2.5e-4, 32
    env copies, rollout 64, 3 epochs, minibatch 1,024 and entropy 0.03, the settings of the
    MA-POCA team of chapter 4.

    Attributes:
        env: the env's name (``hevbook.make_env``).
        frame: ``"world"``, ``"ego"`` or ``"ego_forward"``.
        preset: a preset of the env, or ``None`` for the paper's defaults.
        env_options: env options applied after the preset.
        n_envs: env copies stepped in one process; SB3 sees ``n_envs * n_agents`` slots.
        n_steps: decisions per slot per rollout (the rollout is ``n_steps * n_envs * n_agents``
            agent-steps).
        batch_size: agent-steps per minibatch.
        n_epochs: passes over each rollout.
        lr: Adam's learning rate.
        lr_schedule: ``"constant"`` or ``"linear"`` (to 0 at ``total_steps``).
        gamma: discount.
        gae_lambda: lambda of the generalised advantage estimate.
        clip_range: PPO's clip epsilon.
        ent_coef: entropy bonus.
        vf_coef: weight of the value loss.
        max_grad_norm: gradient clipping.
        hidden: width of the encoder's dense layer and of every MLP layer.
        layers: MLP layers of the policy and of the value head (``net_arch`` ``pi`` and ``vf``).
        share_encoder: the policy and the value head share one grid encoder.
        seed: seeds the networks, the sampling and every episode.
        threads: torch threads (1 when anything else runs on the machine).
    """

    env: str = "push_block"
    frame: str = "world"
    preset: str | None = "book"
    env_options: dict = field(default_factory=dict)
    n_envs: int = 32
    n_steps: int = 64
    batch_size: int = 1024
    n_epochs: int = 3
    lr: float = 2.5e-4
    lr_schedule: str = "constant"
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.03
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 256
    layers: int = 2
    share_encoder: bool = True
    seed: int = 0
    threads: int = 1

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Check every value.

        Raises:
            ValueError: naming the bad value and what is allowed.
        """
        if self.env not in ENVS:
            raise ValueError(f"env={self.env!r} is not allowed; allowed: {sorted(ENVS)}")
        if self.frame not in FRAMES:
            raise ValueError(f"frame={self.frame!r} is not allowed; allowed: {list(FRAMES)}")
        if not isinstance(self.env_options, dict):
            raise ValueError(f"env_options={self.env_options!r} is not allowed; allowed: a "
                             f"dict of option name -> value")
        ENVS[self.env].resolve_options(self.preset, self.env_options)  # preset and options
        ints = {"n_envs": 1, "n_steps": 1, "batch_size": 2, "n_epochs": 1, "hidden": 1,
                "layers": 0, "seed": 0, "threads": 1}
        for name, lo in ints.items():
            value = getattr(self, name)
            if not _is_int(value) or value < lo:
                raise ValueError(f"{name}={value!r} is not allowed; allowed: an integer >= {lo}")
        reals = {"lr": (0.0, 1.0, False), "gamma": (0.0, 1.0, False),
                 "gae_lambda": (0.0, 1.0, True), "clip_range": (0.0, 1.0, False),
                 "ent_coef": (0.0, 1.0, True), "vf_coef": (0.0, 10.0, True),
                 "max_grad_norm": (0.0, 1e6, False)}
        for name, (lo, hi, lo_ok) in reals.items():
            value = getattr(self, name)
            if not _is_num(value) or not (lo <= value if lo_ok else lo < value) or value > hi:
                bracket = "[" if lo_ok else "("
                raise ValueError(f"{name}={value!r} is not allowed; allowed: a number in "
                                 f"{bracket}{lo}, {hi}]")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule={self.lr_schedule!r} is not allowed; allowed: "
                             f"{list(LR_SCHEDULES)}")
        if not isinstance(self.share_encoder, bool):
            raise ValueError(f"share_encoder={self.share_encoder!r} is not allowed; allowed: "
                             f"True or False")

    def to_dict(self) -> dict:
        """The config as JSON-ready values (tuples become lists).

        Returns:
            A dict of field name -> value.
        """
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, values: dict) -> "SB3PPOConfig":
        """A config from :meth:`to_dict`'s output.

        Args:
            values: field name -> value.

        Returns:
            The checked config (lists in ``env_options`` become tuples, as the envs'
            defaults are).

        Raises:
            ValueError: for unknown fields or bad values.
        """
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown config fields {unknown}; allowed: {sorted(known)}")
        values = dict(values)
        if isinstance(values.get("env_options"), dict):  # JSON lists back to option tuples
            values["env_options"] = {k: tuple(v) if isinstance(v, list) else v
                                     for k, v in values["env_options"].items()}
        return cls(**values)

    def make_vec_env(self) -> AgentVecEnv:
        """The :class:`~hevbook.marl.agent_vec_env.AgentVecEnv` of this config.

        Returns:
            ``n_envs`` copies of the env, seeded with ``seed``.
        """
        return AgentVecEnv(self.env, self.n_envs, frame=self.frame, preset=self.preset,
                           env_options=self.env_options, seed=self.seed)

    def policy_kwargs(self) -> dict:
        """The ``policy_kwargs`` of SB3's ``ActorCriticPolicy`` for this config.

        Returns:
            The grid encoder as features extractor, ``net_arch`` and ``normalize_images=False``.
        """
        return dict(features_extractor_class=GridFeaturesExtractor,
                    features_extractor_kwargs=dict(hidden=self.hidden),
                    net_arch=dict(pi=[self.hidden] * self.layers, vf=[self.hidden] * self.layers),
                    normalize_images=False, share_features_extractor=self.share_encoder)


def _make_model(config: SB3PPOConfig, venv: AgentVecEnv):
    from stable_baselines3 import PPO
    from stable_baselines3.common.policies import ActorCriticPolicy

    buffer = config.n_steps * venv.num_envs
    if config.batch_size > buffer:
        raise ValueError(f"batch_size={config.batch_size} is larger than a rollout of "
                         f"n_steps * n_envs * n_agents = {buffer} agent-steps; allowed: "
                         f"batch_size <= {buffer}")
    lr = float(config.lr)
    learning_rate = (lambda progress: lr * progress) if config.lr_schedule == "linear" else lr
    return PPO(ActorCriticPolicy, venv, learning_rate=learning_rate, n_steps=config.n_steps,
               batch_size=config.batch_size, n_epochs=config.n_epochs, gamma=config.gamma,
               gae_lambda=config.gae_lambda, clip_range=config.clip_range,
               ent_coef=config.ent_coef, vf_coef=config.vf_coef,
               max_grad_norm=config.max_grad_norm, policy_kwargs=config.policy_kwargs(),
               seed=config.seed, device="cpu", verbose=0)


# -- checkpoints -----------------------------------------------------------------------------
def checkpoint_paths(run_dir) -> list[Path]:
    """The checkpoints of a run directory, oldest first.

    Args:
        run_dir: a directory written by :func:`train_sb3_ppo`.

    Returns:
        Paths of ``checkpoints/step_*.pt``, by agent-steps.
    """
    folder = Path(run_dir) / CHECKPOINT_DIR
    return sorted(folder.glob("step_*.pt")) if folder.is_dir() else []


def load_checkpoint(path) -> dict:
    """Load a checkpoint file with ``weights_only=True``.

    Args:
        path: a ``.pt`` file written by :func:`train_sb3_ppo`.

    Returns:
        ``{"policy": state_dict of model.policy, "optimizer": its state_dict, "agent_steps",
        "n_updates", "episodes", "episode_counters"}``.
    """
    return torch.load(path, map_location="cpu", weights_only=True)


def _save_checkpoint(run_dir: Path, model, venv: AgentVecEnv, keep: int) -> Path:
    steps = int(model.num_timesteps)
    state = {"policy": model.policy.state_dict(),
             "optimizer": model.policy.optimizer.state_dict(),
             "agent_steps": steps, "n_updates": int(model._n_updates),
             "episodes": int(venv.episodes),
             "episode_counters": [int(x) for x in venv.episode_counters]}
    path = run_dir / CHECKPOINT_DIR / f"step_{steps:012d}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(str(path), lambda f: torch.save(state, f))
    for old in checkpoint_paths(run_dir)[:-keep]:
        old.unlink()
    return path


# -- training --------------------------------------------------------------------------------
class _RunCallback(BaseCallback):
    """Logs a CSV row and maybe saves a checkpoint at each rollout start (after the update
    of the previous rollout, so a checkpoint's weights have trained on all its steps)."""

    def __init__(self, run_dir: Path | None, venv: AgentVecEnv, checkpoint_every: int,
                 keep: int, bar=None):
        super().__init__(verbose=0)
        self.run_dir, self.venv, self.bar = run_dir, venv, bar
        self.checkpoint_every, self.keep = checkpoint_every, keep
        self.last_saved = None
        self.last_logged = None
        self.t_start = None  # wall time of the first rollout (setup excluded)
        self._t_last = None
        self._steps_last = 0

    def _on_step(self) -> bool:
        if self.bar is not None:
            self.bar.update(self.training_env.num_envs)
        return True

    def _log_row(self) -> None:
        now, steps = time.perf_counter(), int(self.model.num_timesteps)
        if self._t_last is None or steps == self.last_logged:
            self._t_last, self._steps_last = now, steps
            return
        eps = self.venv.pop_team_episodes()
        fps = (steps - self._steps_last) / max(now - self._t_last, 1e-9)
        mean = (lambda key: float(np.mean([e[key] for e in eps])) if eps else "")
        row = {"agent_steps": steps, "env_steps": steps // self.venv.n_agents,
               "episodes": self.venv.episodes, "mean_return": mean("r"),
               "success_rate": mean("success"), "mean_length": mean("l"), "fps": round(fps, 1)}
        with open(self.run_dir / LOG_FILE, "a", newline="") as f:
            csv.DictWriter(f, LOG_COLUMNS).writerow(row)
        if self.bar is not None and eps:
            self.bar.set_postfix(ret=f"{row['mean_return']:.2f}",
                                 success=f"{row['success_rate']:.2f}", fps=f"{fps:.0f}")
        self._t_last, self._steps_last, self.last_logged = now, steps, steps

    def _maybe_save(self, force: bool = False) -> None:
        steps = int(self.model.num_timesteps)
        if steps == self.last_saved:
            return
        if force or self.last_saved is None or steps - self.last_saved >= self.checkpoint_every:
            _save_checkpoint(self.run_dir, self.model, self.venv, self.keep)
            self.last_saved = steps

    def _on_rollout_start(self) -> None:
        if self.t_start is None:
            self.t_start = time.perf_counter()
        if self.run_dir is None:
            return
        self._log_row()
        if self.last_saved is None:
            self.last_saved = int(self.model.num_timesteps)  # nothing new to save yet
        self._maybe_save()

    def _on_training_end(self) -> None:
        if self.run_dir is None:
            return
        self._log_row()
        self._maybe_save(force=True)


def _config_differences(saved: dict, config: SB3PPOConfig) -> list[str]:
    now = config.to_dict()
    return [f"{k}: saved {saved.get(k)!r}, given {now.get(k)!r}"
            for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]


def train_sb3_ppo(config: SB3PPOConfig, total_steps: int, out_dir, resume: bool = False,
                  progress: bool = True, log: Callable[[str], None] | None = print,
                  checkpoint_every: int = 200_000, keep_checkpoints: int = 3) -> dict:
    """Train the shared-parameter PPO baseline with ``stable_baselines3.PPO``.

    The run directory gets ``config.json``, ``log.csv`` (columns :data:`LOG_COLUMNS`, one row
    per rollout, the team episodes finished since the previous row) and
    ``checkpoints/step_<agent_steps>.pt``: ``{"policy": state_dict of model.policy,
    "optimizer", "agent_steps", "n_updates", "episodes", "episode_counters"}``, written
    atomically (a temporary file, then a rename) and loadable with ``weights_only=True``.

    ``resume`` restores from the latest checkpoint the policy's weights, Adam's state, the
    agent-step and update counters and the episode counters of the env copies (so the episode
    seeds continue). Not restored: the rollout in progress when the run stopped (its steps
    are collected again), the env copies' episodes in progress (fresh episodes start), and
    torch's random stream (re-seeded from ``seed`` and the step counter). Rows of ``log.csv``
    after the checkpoint are dropped, since those steps are run again.

    It sets torch's thread count of the process to ``config.threads``. The CSV's
    ``mean_return``, ``success_rate`` and ``mean_length`` are over the team episodes (the sum of
    the group reward, ``env.success``, decisions) that ended since the previous row, blank when
    none did; ``agent_steps`` counts every slot's steps, padded ones included, and
    ``env_steps`` the decisions of the env copies.

    Args:
        config: the hyperparameters.
        total_steps: agent-steps of the whole run (resumed steps included); SB3 finishes the
            rollout in progress, so a run can overshoot by up to one rollout.
        out_dir: the run directory.
        resume: continue from the latest checkpoint in ``out_dir`` (a fresh start if none).
        progress: show a tqdm progress bar.
        log: receives one-line messages (``None``: silent).
        checkpoint_every: agent-steps between checkpoints (one is always saved at the end).
        keep_checkpoints: how many of the latest checkpoints to keep.

    Returns:
        ``{"out_dir", "checkpoint", "agent_steps", "episodes", "seconds"}``.

    Raises:
        ValueError: a bad ``total_steps``, ``checkpoint_every`` or ``keep_checkpoints``, a
            config that differs from the saved one on resume, or a batch larger than a rollout.
        FileExistsError: ``out_dir`` already holds a run and ``resume`` is false.
    """
    from tqdm import tqdm

    config.validate()
    for name, value, lo in (("total_steps", total_steps, 1),
                            ("checkpoint_every", checkpoint_every, 1),
                            ("keep_checkpoints", keep_checkpoints, 1)):
        if not _is_int(value) or value < lo:
            raise ValueError(f"{name}={value!r} is not allowed; allowed: an integer >= {lo}")
    say = log or (lambda message: None)
    run_dir = Path(out_dir)
    config_path, log_path = run_dir / CONFIG_FILE, run_dir / LOG_FILE
    latest = checkpoint_paths(run_dir)[-1:] if run_dir.is_dir() else []
    if config_path.exists() or latest:
        if not resume:
            raise FileExistsError(f"{run_dir} already holds a run; pass resume=True to "
                                  f"continue it, or choose another out_dir")
        if config_path.exists():
            diff = _config_differences(json.loads(config_path.read_text()), config)
            if diff:
                raise ValueError(f"config differs from the one saved in {config_path}: "
                                 + "; ".join(diff) + "; allowed: the saved config on resume")
    torch.set_num_threads(config.threads)
    venv = config.make_vec_env()
    model = _make_model(config, venv)
    state = load_checkpoint(latest[0]) if (resume and latest) else None
    if state is not None:
        model.policy.load_state_dict(state["policy"])
        model.policy.optimizer.load_state_dict(state["optimizer"])
        model.num_timesteps = int(state["agent_steps"])
        model._n_updates = int(state["n_updates"])
        venv.episodes = int(state["episodes"])
        venv.episode_counters = [int(x) for x in state["episode_counters"]]
        torch.manual_seed(int(np.random.SeedSequence(
            config.seed, spawn_key=(int(state["agent_steps"]),)).generate_state(1)[0]))
        say(f"resuming {run_dir} at {model.num_timesteps:,} agent-steps from {latest[0].name}")
    config_path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(str(config_path), lambda f: f.write(
        (json.dumps(config.to_dict(), indent=2) + "\n").encode()))
    _trim_log(log_path, model.num_timesteps if state is not None else None)
    start_steps = int(model.num_timesteps)
    remaining = max(total_steps - start_steps, 0)
    bar = tqdm(total=total_steps, initial=start_steps, unit="agent-step", disable=not progress,
               desc=f"sb3 ppo {config.env}/{config.frame}")
    callback = _RunCallback(run_dir, venv, checkpoint_every, keep_checkpoints, bar=bar)
    t0 = time.perf_counter()
    try:
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=callback,
                        reset_num_timesteps=state is None)
        else:
            callback.init_callback(model)
            callback.on_training_end()
    finally:
        bar.close()
        venv.close()
    seconds = time.perf_counter() - t0
    ckpt = checkpoint_paths(run_dir)[-1]
    say(f"trained {model.num_timesteps - start_steps:,} agent-steps in {seconds:.0f} s "
        f"({venv.episodes:,} episodes); checkpoint {ckpt}")
    return {"out_dir": str(run_dir), "checkpoint": str(ckpt),
            "agent_steps": int(model.num_timesteps), "episodes": int(venv.episodes),
            "seconds": seconds}


def _trim_log(path: Path, up_to: int | None) -> None:
    """Start ``log.csv`` (a fresh run) or drop its rows after ``up_to`` agent-steps."""
    rows = []
    if up_to is not None and path.exists():
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["agent_steps"]) <= up_to]

    text = io.StringIO(newline="")
    w = csv.DictWriter(text, LOG_COLUMNS)
    w.writeheader()
    w.writerows(rows)
    write_atomic(str(path), lambda f: f.write(text.getvalue().encode()))


# -- playing ---------------------------------------------------------------------------------
class SB3TeamPolicy:
    """A trained baseline as an hevbook team policy ``policy(env, observations) -> actions``.

    Every live agent acts from its own observation with the shared network, in one batch.

    Args:
        path: a run directory (its latest checkpoint) or a checkpoint file inside one
            (``config.json`` is read from the run directory).
        deterministic: take each branch's most likely action; ``False`` samples.
        seed: seeds the sampling (only read when ``deterministic`` is false).

    Raises:
        FileNotFoundError: no config or no checkpoint at ``path``.

    Attributes:
        config: the run's :class:`SB3PPOConfig`.
        policy: SB3's ``ActorCriticPolicy`` with the trained weights, in eval mode.
        agent_steps: the agent-steps the checkpoint was trained for.
    """

    def __init__(self, path, deterministic: bool = True, seed: int = 0):
        from stable_baselines3.common.policies import ActorCriticPolicy

        path = Path(path)
        if path.is_dir():
            ckpts = checkpoint_paths(path)
            if not ckpts:
                raise FileNotFoundError(f"no checkpoint in {path / CHECKPOINT_DIR}")
            run_dir, ckpt = path, ckpts[-1]
        else:
            ckpt = path
            run_dir = path.parent.parent if path.parent.name == CHECKPOINT_DIR else path.parent
        if not (run_dir / CONFIG_FILE).exists():
            raise FileNotFoundError(f"no {CONFIG_FILE} in {run_dir}")
        self.config = SB3PPOConfig.from_dict(json.loads((run_dir / CONFIG_FILE).read_text()))
        state = load_checkpoint(ckpt)
        probe = self.make_env()
        agent = probe.possible_agents[0]
        self.policy = ActorCriticPolicy(probe.observation_space(agent), probe.action_space(agent),
                                        lr_schedule=lambda _: 0.0,
                                        **self.config.policy_kwargs())
        probe.close()
        self.policy.load_state_dict(state["policy"])
        self.policy.set_training_mode(False)
        self.agent_steps = int(state["agent_steps"])
        self.deterministic = deterministic
        self.rng = np.random.default_rng(seed)

    def make_env(self, render_mode: str | None = None):
        """An env like the ones the policy was trained in.

        Args:
            render_mode: ``None`` or ``"rgb_array"``.

        Returns:
            ``hevbook.make_env`` of the run's env, frame, preset and options.
        """
        c = self.config
        return make_env(c.env, frame=c.frame, render_mode=render_mode, preset=c.preset,
                        **c.env_options)

    def __call__(self, env, observations) -> dict:
        """Actions of the live agents of ``env`` from their observations.

        Args:
            env: the env (its ``agents`` and ``frame`` are read).
            observations: ``{agent: grid}`` for at least the live agents.

        Returns:
            ``{agent: action}``: an int64 array ``[ns, ew]`` in the world frame, an ``int`` in
            the ego frames.
        """
        agents = list(env.agents)
        if not agents:
            return {}
        obs = torch.as_tensor(np.stack([observations[a] for a in agents]), dtype=torch.float32)
        with torch.no_grad():
            dist = self.policy.get_distribution(obs)
            cats = dist.distribution if isinstance(dist.distribution, list) \
                else [dist.distribution]
            if self.deterministic:
                acts = np.stack([c.probs.argmax(dim=1).numpy() for c in cats], axis=1)
            else:
                acts = np.stack([self._sample(c.probs.numpy()) for c in cats], axis=1)
        if env.controller == "compass":
            return {a: acts[k].astype(np.int64) for k, a in enumerate(agents)}
        return {a: int(acts[k, 0]) for k, a in enumerate(agents)}

    def _sample(self, probs: np.ndarray) -> np.ndarray:
        u = self.rng.random((probs.shape[0], 1))
        return np.minimum((probs.cumsum(axis=1) < u).sum(axis=1), probs.shape[1] - 1)


# -- throughput ------------------------------------------------------------------------------
def measure_sb3_throughput(config: SB3PPOConfig, agent_steps: int) -> dict:
    """Agent-steps per second of the whole SB3 learner (collection and updates), for
    ``hevbook bench train``.

    Trains a fresh model for ``agent_steps`` (rounded up to whole rollouts) with
    ``config.threads`` torch threads and times it from the first rollout on (building the
    model and the first reset excluded). Padded slots of removed agents count as agent-steps.

    Args:
        config: the hyperparameters (env, rollout and network sizes, threads).
        agent_steps: how many agent-steps to train.

    Returns:
        ``{"trainer", "env", "frame", "preset", "threads", "n_envs", "num_envs", "n_steps",
        "batch_size", "n_epochs", "agent_steps", "seconds", "agent_steps_per_s",
        "env_steps_per_s"}``.

    Raises:
        ValueError: ``agent_steps`` below 1.
    """
    config.validate()
    if not _is_int(agent_steps) or agent_steps < 1:
        raise ValueError(f"agent_steps={agent_steps!r} is not allowed; allowed: an integer >= 1")
    threads_before = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        venv = config.make_vec_env()
        model = _make_model(config, venv)
        callback = _RunCallback(None, venv, checkpoint_every=1, keep=1)
        model.learn(total_timesteps=int(agent_steps), callback=callback)
        seconds = time.perf_counter() - callback.t_start
        venv.close()
    finally:
        torch.set_num_threads(threads_before)
    steps = int(model.num_timesteps)
    return {"trainer": "sb3_ppo", "env": config.env, "frame": config.frame,
            "preset": config.preset, "threads": config.threads, "n_envs": config.n_envs,
            "num_envs": venv.num_envs, "n_steps": config.n_steps,
            "batch_size": config.batch_size, "n_epochs": config.n_epochs,
            "agent_steps": steps, "seconds": seconds, "agent_steps_per_s": steps / seconds,
            "env_steps_per_s": steps / venv.n_agents / seconds}


__all__ = ["GridFeaturesExtractor", "LOG_COLUMNS", "SB3PPOConfig", "SB3TeamPolicy",
           "checkpoint_paths", "load_checkpoint", "measure_sb3_throughput", "train_sb3_ppo"]
