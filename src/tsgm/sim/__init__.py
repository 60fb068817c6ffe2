"""Simulator: procedural semantic houses, MuJoCo panoramic rendering, navigation grid, oracle.

Importing this package sets the CPU-rendering defaults before MuJoCo loads (see
docs/rendering.md): ``MUJOCO_GL=egl`` (headless EGL, Mesa llvmpipe on CPU machines) and
``LP_NUM_THREADS=0`` (llvmpipe renders in the calling thread: 1.5-2.4x faster for our small
views, and forking after a GL context no longer hangs). Both can be overridden by the caller.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

GENERATOR_VERSION = 1
"""Version of the procedural house generator. A house is a pure function of
(GENERATOR_VERSION, seed); bump it whenever generated houses change, and regenerate the episode
sets (their files record the version they were made with and are refused otherwise)."""
