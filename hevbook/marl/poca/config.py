"""MA-POCA, part 1: the config, every hyperparameter of a run in one dataclass, and the envs
it makes (:mod:`hevbook.marl.poca` gives the reading order)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

from ..networks import DEFAULT_CONV


# ------------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------------
@dataclass
class POCAConfig:
    """Every hyperparameter of an MA-POCA run (printed at the start, saved with checkpoints).

    Attributes:
        env: env name (``hevbook.ENV_NAMES``).
        frame: ``world``, ``ego`` or ``ego_forward``.
        preset: the env preset (``None``: the paper's task); ignored when ``curriculum`` is set.
        env_options: extra env options, applied after the preset (or after every stage's).
        curriculum: presets to train on in order; the run moves to the next stage when the
            success rate of the last ``promote_window`` episodes reaches ``promote_success``.
        promote_success: success rate that promotes to the next curriculum stage.
        promote_window: finished episodes the success rate is measured over.
        seed: seeds the networks, the sampling and every env reset.
        n_envs: env copies stepped in lockstep, with one batched forward pass per step.
        horizon: decisions per env copy per rollout (the buffer holds
            ``n_envs * horizon`` env steps, ``x agents`` agent steps).
        epochs: passes over each rollout.
        minibatch: agent steps per gradient step (rounded to whole env steps).
        lr: initial Adam learning rate; ``lr_final`` at the end of the run (linear).
        lr_final: final learning rate.
        beta: initial entropy bonus; ``beta_final`` at the end.
        beta_final: final entropy bonus.
        epsilon: initial PPO clip; ``epsilon_final`` at the end.
        epsilon_final: final PPO clip.
        gamma: discount.
        lam: lambda of the lambda-returns.
        hidden: width of the encoders' dense layer and of the MLPs.
        layers: dense layers of the MLPs after the encoder.
        conv: ``(filters, kernel, stride)`` of the grid encoder's convolutions.
        embed: width of the critic's entity embeddings.
        heads: attention heads of the critic.
        value_coef: weight of the value and baseline losses.
        baseline_coef: weight of the baseline loss within them.
        max_grad_norm: gradient clipping norm.
        normalize_advantages: standardise advantages per minibatch.
        threads: torch threads.
        collector_process: play the rollouts in a second process (one more core) while the
            learner updates on the previous rollout
            (:class:`~hevbook.marl.poca.rollout.AsyncCollector`); the data is then one update
            old. The process is started with ``spawn``, so a script that trains this way needs
            the usual ``if __name__ == "__main__":`` guard.
    """

    env: str = "push_block"
    frame: str = "world"
    preset: str | None = None
    env_options: dict = field(default_factory=dict)
    curriculum: tuple = ()
    promote_success: float = 0.8
    promote_window: int = 100
    seed: int = 0
    n_envs: int = 16
    horizon: int = 64
    epochs: int = 3
    minibatch: int = 1024
    lr: float = 3e-4
    lr_final: float = 0.0
    beta: float = 0.01
    beta_final: float = 1e-5
    epsilon: float = 0.2
    epsilon_final: float = 0.1
    gamma: float = 0.99
    lam: float = 0.95
    hidden: int = 256
    layers: int = 2
    conv: tuple = DEFAULT_CONV
    embed: int = 128
    heads: int = 4
    value_coef: float = 0.5
    baseline_coef: float = 0.5
    max_grad_norm: float = 0.5
    normalize_advantages: bool = True
    threads: int = 1
    collector_process: bool = False

    def __post_init__(self):
        import hevbook

        self.curriculum = tuple(self.curriculum)
        try:  # as JSON would give them back, so a saved config compares equal to the given one
            self.env_options = json.loads(json.dumps(dict(self.env_options)))
        except (TypeError, ValueError) as err:
            raise ValueError(f"env_options must be a dict of JSON values, got "
                             f"{self.env_options!r}") from err
        self.conv = tuple(tuple(int(v) for v in c) for c in self.conv)
        if self.env not in hevbook.ENV_NAMES:
            raise ValueError(f"unknown env {self.env!r}; allowed: {list(hevbook.ENV_NAMES)}")
        if self.frame not in hevbook.FRAMES:
            raise ValueError(f"unknown frame {self.frame!r}; allowed: {list(hevbook.FRAMES)}")
        positive = ("n_envs", "horizon", "epochs", "minibatch", "hidden", "embed", "heads",
                    "threads", "promote_window")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.layers < 0:
            raise ValueError(f"layers must be >= 0, got {self.layers!r}")
        for name in ("gamma", "lam", "promote_success"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("lr", "lr_final", "beta", "beta_final", "epsilon", "epsilon_final",
                     "value_coef", "baseline_coef", "max_grad_norm"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.lr <= 0 or self.epsilon <= 0:
            raise ValueError(f"lr and epsilon must be positive, got lr={self.lr!r}, "
                             f"epsilon={self.epsilon!r}")
        if self.embed % self.heads:
            raise ValueError(f"embed ({self.embed}) must be a multiple of heads ({self.heads})")
        envs = hevbook.envs.ENVS[self.env]
        for preset in self.stages():
            envs.resolve_options(preset, self.env_options)  # raises for a bad preset / option

    def stages(self) -> tuple:
        """The presets trained on, in order: the curriculum, or ``(preset,)``."""
        return self.curriculum or (self.preset,)

    def to_json(self) -> str:
        """The config as JSON (for the run directory)."""
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "POCAConfig":
        """The config saved by :meth:`to_json`.

        Args:
            text: the JSON text.

        Returns:
            The config (checked again).

        Raises:
            ValueError: unknown keys or bad values.
        """
        data = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown POCAConfig keys {unknown}; allowed: {sorted(known)}")
        return cls(**data)

# ------------------------------------------------------------------------------------------------
# The envs a config makes
# ------------------------------------------------------------------------------------------------
def make_stage_env(config: POCAConfig, preset):
    """One env of a curriculum stage (or of the run's preset).

    Args:
        config: the run's config (env, frame, env options).
        preset: the stage's preset.

    Returns:
        The env.
    """
    import hevbook

    return hevbook.make_env(config.env, frame=config.frame, preset=preset, **config.env_options)
