"""tsgm: Topological Semantic Graph Memory for image-goal navigation on procedural MuJoCo houses.

``import tsgm`` registers the gymnasium env ``tsgm/ImageGoalNav-v0`` (gymnasium 1.x loads no
plugins, so the package does it): the registration names its entry point as a string, so
neither torch nor MuJoCo is imported and no GL context is made until ``gym.make``.
"""

__version__ = "0.1.0"

from tsgm.env import ENV_ID, register_envs  # noqa: E402  (registers the env)

__all__ = ["ENV_ID", "__version__", "register_envs"]
