"""The package installs and runs as a new user gets it: a wheel (``python -m build``) installed
without the checkout (``pip install --no-deps --target``, over this venv's dependencies), its
entry points and the README's environment example run from a directory outside the checkout,
with the configs and episode sets read from the installed package."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from setuptools import find_packages

ROOT = Path(__file__).resolve().parents[1]
#: what the wheel is built from (the rest of the checkout, data/checkpoints included, is not
#: package data)
SOURCES = ("pyproject.toml", "README.md", "LICENSE", "src", "conf", "data/episodes")


def test_the_package_list_holds_every_subpackage():
    """pyproject.toml lists its packages by hand (the configs and episode sets are mapped in
    from outside src/): a new subpackage under src/tsgm must be added there too."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert sorted(tool["packages"]) == sorted(find_packages(str(ROOT / "src"))
                                              + ["tsgm.conf", "tsgm.episode_sets"])
    assert tool["package-dir"] == {"": "src", "tsgm.conf": "conf",
                                   "tsgm.episode_sets": "data/episodes"}


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    """Build the wheel from a copy of the sources (the checkout stays untouched), install it
    into a bare target directory and return the environment that runs it from elsewhere."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src_copy"
    skip = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.so")
    for name in SOURCES:
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=skip)
        else:
            shutil.copy2(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "build", "--wheel", "--no-isolation",
                    "--outdir", str(tmp / "dist"), str(src)],
                   check=True, capture_output=True, timeout=300)
    wheel = next((tmp / "dist").glob("tsgm-*.whl"))
    site = tmp / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                    "--target", str(site), str(wheel)], check=True, capture_output=True,
                   timeout=300)
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "MUJOCO_GL": "egl"}
    return {"site": site, "cwd": elsewhere, "env": env, "wheel": wheel}


def _run(installed: dict, argv: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    res = subprocess.run(argv, cwd=installed["cwd"], env=installed["env"], capture_output=True,
                         text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def test_the_wheel_holds_the_checkouts_configs_and_episode_sets(installed):
    site = installed["site"]
    for checkout, package in ((ROOT / "conf", site / "tsgm" / "conf"),
                              (ROOT / "data" / "episodes", site / "tsgm" / "episode_sets")):
        ours = {p.relative_to(checkout): p.read_bytes()
                for p in checkout.rglob("*") if p.suffix in (".yaml", ".json")}
        theirs = {p.relative_to(package): p.read_bytes()
                  for p in package.rglob("*") if p.suffix in (".yaml", ".json")}
        assert ours and ours == theirs


def test_the_readme_environment_example_runs_from_the_wheel(installed):
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## The environment in five lines", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    probe = (code + "\nimport json, tsgm, tsgm.env.episodes as E\n"
             "print(json.dumps([tsgm.__file__, str(E.EPISODES_DIR), sorted(obs), "
             "obs['rgb'].shape, bool(terminated)]))\n")
    out = _run(installed, [sys.executable, "-c", probe]).stdout.strip().splitlines()[-1]
    package, episodes_dir, keys, shape, terminated = json.loads(out)
    site = str(installed["site"])
    assert package.startswith(site) and episodes_dir.startswith(site)  # not the checkout's
    assert {"rgb", "depth", "goal_rgb", "goal_depth"} <= set(keys)
    assert shape == [64, 252, 3] and terminated is False  # one step of a test_mini episode


@pytest.mark.slow  # ~20 s: two stages from the wheel
def test_evaluate_and_train_run_from_the_wheel_outside_the_checkout(installed):
    bin_dir = installed["site"] / "bin"
    _run(installed, [str(bin_dir / "tsgm-evaluate"), "agent=oracle", "episodes=test_mini",
                     "preset=smoke", "hydra.run.dir=eval"])
    metrics = json.loads((installed["cwd"] / "eval" / "metrics.json").read_text())
    assert metrics["episodes"] == 3 and metrics["overall"]["success"] == 1.0  # the oracle
    _run(installed, [str(bin_dir / "tsgm-train"), "preset=smoke", "hydra.run.dir=train"])
    metrics = json.loads((installed["cwd"] / "train" / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["steps"] == 12
    assert (installed["cwd"] / "train" / "checkpoints" / "last.ckpt").exists()


def test_the_wheel_carries_the_native_step_built_at_install(installed):
    """With a C compiler at build time the wheel holds the compiled graph step, and the
    installed package loads it from the install, not from a runtime compile."""
    if shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler: the wheel is built without the optional extension")
    built = list((installed["site"] / "tsgm" / "memory" / "native").glob("_graph_step*.so"))
    assert len(built) == 1
    probe = ("from tsgm.memory import native\n"
             "print(native.library_path())\n")
    env = {k: v for k, v in installed["env"].items() if k != "TSGM_NATIVE"}
    res = subprocess.run([sys.executable, "-c", probe], cwd=installed["cwd"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    assert Path(res.stdout.strip().splitlines()[-1]) == built[0]
