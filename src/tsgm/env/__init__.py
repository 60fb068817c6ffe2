"""Gymnasium image-goal navigation env, episode sets, detectors."""

from __future__ import annotations

ENV_ID = "tsgm/ImageGoalNav-v0"


def register_envs() -> None:
    """Register ``tsgm/ImageGoalNav-v0`` (run by ``import tsgm``; idempotent)."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(
            id=ENV_ID,
            entry_point="tsgm.env.nav_env:ImageGoalNavEnv",
            disable_env_checker=True,
            order_enforce=True,
        )


register_envs()
