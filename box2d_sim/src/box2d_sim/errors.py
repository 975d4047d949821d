"""Exceptions raised by the simulator core.

One class per kind of failure, so callers (the ROS node, the Gym envs, tests) can tell a
bad file from an impossible scenario from a bad command without parsing messages.
"""

from __future__ import annotations

__all__ = ["CommandError", "ConfigError", "ScenarioError", "SimError"]


class SimError(Exception):
    """Base class of every error the simulator core raises on purpose."""


class ConfigError(SimError, ValueError):
    """A YAML file or a parameter set is malformed; the message names the file and key.

    Also a ValueError: both packages and the training code raise it for every bad setting
    (box2d_sim.config), and callers that only know "a bad value" catch that.
    """


class ScenarioError(SimError):
    """Scenario settings that cannot be satisfied (too many obstacles, bad distances)."""


class CommandError(SimError):
    """A velocity command that cannot be applied (NaN or infinite values)."""
