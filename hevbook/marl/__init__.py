"""Multi-agent reinforcement learning: the honest measuring stick first (:mod:`.stats`)."""

from .stats import (episode_summary, interquartile_mean, probability_of_improvement,
                    stratified_bootstrap_ci)

__all__ = ["episode_summary", "interquartile_mean", "probability_of_improvement",
           "stratified_bootstrap_ci"]
