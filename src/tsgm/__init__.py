"""tsgm: Topological Semantic Graph Memory for image-goal navigation on procedural MuJoCo houses."""

__version__ = "0.1.0"
