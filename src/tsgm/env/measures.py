"""The episode measures of image-goal navigation, one definition each (the env and the oracle's
rollout both use these).

* Success: STOP called within ``success_distance`` (1 m) of the goal, geodesic.
* SPL (Anderson et al. 2018): ``S * l / max(p, l)``, ``l`` the shortest path length, ``p`` the
  path the agent took.
* Soft SPL (habitat-lab): ``(1 - d_T / d_0) * l / max(p, l)`` clipped at 0, ``d_T`` / ``d_0``
  the final / initial geodesic distance to the goal: progress instead of success.
"""

from __future__ import annotations

__all__ = ["efficiency", "soft_spl", "spl", "stop_succeeds"]


def stop_succeeds(geodesic_to_goal: float, success_distance: float) -> bool:
    """Whether a STOP at this geodesic distance to the goal is a success."""
    return geodesic_to_goal <= success_distance


def efficiency(shortest: float, path_length: float) -> float:
    """``l / max(p, l)`` (1 for a zero-length episode)."""
    longest = max(path_length, shortest)
    return 1.0 if longest <= 0 else shortest / longest


def spl(success: bool, shortest: float, path_length: float) -> float:
    return float(success) * efficiency(shortest, path_length)


def soft_spl(final_distance: float, start_distance: float, shortest: float,
             path_length: float) -> float:
    progress = max(0.0, 1.0 - final_distance / max(start_distance, 1e-9))
    return progress * efficiency(shortest, path_length)
