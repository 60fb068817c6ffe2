"""The native backend of ``GraphBuilder``: Algorithm 1's step as one C call (``graph_step.c``).

The torch path of ``GraphBuilder.update`` dispatches ~250 small aten ops per step, whose fixed
cost (~4 us each on a busy 2-core CPU) is most of the step at the default sizes. The C step does
the same work in one call, loaded with ``ctypes`` from one of two places:

1. **built at install time**: ``pip install`` compiles it as the package's optional extension
   ``tsgm.memory.native._graph_step`` where a C compiler is found (pyproject.toml); used unless
   ``graph_step.c`` is newer than it (an edited checkout) or ``TSGM_NATIVE=compile``;
2. **compiled on first use** (the fallback) with the system C compiler (``$CC``, else ``cc``)
   into a cache directory -- ``$TSGM_NATIVE_CACHE``, else ``$XDG_CACHE_HOME/tsgm/native``, else
   ``~/.cache/tsgm/native`` -- keyed by the source, the flags and the compiler (well under a
   second).

Either way the library's ABI number and its struct layout (``tsgm_graph_layout``: sizes and
offsets, against the ctypes mirror below) are checked on load. Where neither works,
``library()`` raises ``NativeUnavailable`` saying why, and ``GraphBuilder(backend="auto")``
falls back to the torch path (with one warning).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.machinery
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from tsgm.memory.graph import GraphConfig, GraphState

__all__ = ["NativeUnavailable", "available", "cache_dir", "check_layout", "forget_library",
           "installed_library", "library", "library_path", "make_config", "step"]

ABI = 2  # TSGM_GRAPH_ABI of graph_step.c: the layout of the structs below
SOURCE = Path(__file__).with_name("graph_step.c")
STALE_SLACK_S = 60.0  # graph_step.c this much newer than the installed build: it was edited
# No -march=native: one cached library must run on any CPU of the architecture (a cache in a
# shared home directory is used by several machines). No -ffast-math: comparisons with the
# thresholds and NaN must behave as in torch.
CFLAGS = ("-O3", "-std=c11", "-shared", "-fPIC", "-fno-math-errno")

_i64, _i32, _f32, _f64, _ptr = (ctypes.c_int64, ctypes.c_int32, ctypes.c_float, ctypes.c_double,
                                ctypes.c_void_p)
FEATURE_UPDATE_CODES = {"always": 0, "other": 1, "never": 2}


class NativeUnavailable(RuntimeError):
    """The C step cannot be built or loaded here (the message says why)."""


class Config(ctypes.Structure):
    _fields_ = [
        ("B", _i64), ("N", _i64), ("M", _i64), ("Kn", _i64), ("Di", _i64), ("Do", _i64),
        ("K", _i64), ("tau_i", _f32), ("tau_o", _f32), ("tau_co", _f64),
        ("co_memory", _i32), ("co_in_double", _i32), ("empty_co_passes", _i32),
        ("neighbor_hops", _i32), ("num_candidates", _i64), ("max_neighbor_nodes", _i64),
        ("connect_matched_objects", _i32), ("relocalize_updates_current", _i32),
        ("replace_lru", _i32), ("feature_update", _i32),
    ]


# GraphState fields in the order of graph_step.c's State struct, with the dtype each must have
STATE_FIELDS: tuple[tuple[str, torch.dtype], ...] = (
    ("image_features", torch.float32), ("image_mask", torch.bool),
    ("image_created", torch.long), ("image_last_visit", torch.long), ("A_im", torch.bool),
    ("node_objects", torch.long), ("object_features", torch.float32),
    ("object_categories", torch.long), ("object_scores", torch.float32),
    ("object_mask", torch.bool), ("object_last_seen", torch.long), ("current_node", torch.long),
    ("step", torch.long), ("stats", torch.long),
)


class State(ctypes.Structure):
    _fields_ = [(name, _ptr) for name, _ in STATE_FIELDS]


class Inputs(ctypes.Structure):
    _fields_ = [(name, _ptr) for name in ("f", "sims", "det_features", "det_categories",
                                          "det_scores", "det_mask", "active")]


def cache_dir() -> Path:
    """Where compiled libraries are kept (see the module docstring)."""
    if os.environ.get("TSGM_NATIVE_CACHE"):
        return Path(os.environ["TSGM_NATIVE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "tsgm" / "native"


def _compiler() -> tuple[str, str]:
    """The C compiler (path) and its version line; NativeUnavailable if there is none."""
    cc = os.environ.get("CC") or "cc"
    path = shutil.which(cc)
    if path is None:
        raise NativeUnavailable(f"no C compiler: {cc!r} (from $CC, default 'cc') is not on PATH; "
                                "install gcc (Debian: apt-get install gcc libc6-dev) or set CC")
    try:
        version = subprocess.run([path, "--version"], capture_output=True, text=True,
                                 timeout=30).stdout.splitlines()[:1]
    except (OSError, subprocess.SubprocessError) as err:
        raise NativeUnavailable(f"C compiler {path} does not run: {err}") from err
    return path, (version or [""])[0]


def _build(directory: Path, cc: str, name: str) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / name
    if target.exists():
        return target
    # compile to a private name, then rename: concurrent processes never load a partial file
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{name}.", suffix=".tmp")
    os.close(fd)
    try:
        result = subprocess.run([cc, *CFLAGS, str(SOURCE), "-o", tmp, "-lm"],
                                capture_output=True, text=True, timeout=300)
        if result.returncode != 0:
            raise NativeUnavailable(f"compiling {SOURCE} with {cc} failed:\n{result.stderr}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def library() -> ctypes.CDLL:
    """The compiled C step (built on first use; cached on disk and in this process). A failure
    is cached too: without a compiler, ``GraphBuilder(backend="auto")`` asks on every update,
    and must not search PATH or recompile each time."""
    lib = _load()
    if isinstance(lib, NativeUnavailable):
        raise NativeUnavailable(str(lib))
    return lib


def forget_library() -> None:
    """Drop this process's cached library or failure (the next ``library()`` tries again, e.g.
    after installing a compiler or changing ``$CC`` / ``$TSGM_NATIVE_CACHE``)."""
    _load.cache_clear()


@functools.cache
def _load() -> ctypes.CDLL | NativeUnavailable:
    try:
        return _load_library()
    except NativeUnavailable as err:
        return err


def installed_library() -> Path | None:
    """The step built at install time (the package's extension), if there is one that is not
    older than ``graph_step.c`` (an edited checkout). An installer writes the two files within
    moments of each other in either order, hence the slack."""
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = Path(__file__).with_name(f"_graph_step{suffix}")
        if path.is_file():
            stale = (SOURCE.is_file()
                     and SOURCE.stat().st_mtime > path.stat().st_mtime + STALE_SLACK_S)
            return None if stale else path
    return None


def library_path() -> Path:
    """The file the C step was loaded from (NativeUnavailable if it cannot be)."""
    library()
    return Path(_load().tsgm_path)


def _load_library() -> ctypes.CDLL:
    installed = None if os.environ.get("TSGM_NATIVE") == "compile" else installed_library()
    if installed is not None:
        try:
            return _open(installed)
        except NativeUnavailable:
            pass  # e.g. built by another compiler version: compile our own below
    if not SOURCE.is_file():
        raise NativeUnavailable(f"{SOURCE} is missing from the installed package")
    cc, version = _compiler()
    key = hashlib.sha256(b"\0".join([SOURCE.read_bytes(), " ".join(CFLAGS).encode(),
                                     version.encode(), platform.machine().encode()]))
    name = f"graph_step-{key.hexdigest()[:16]}.so"
    try:
        path = _build(cache_dir(), cc, name)
    except OSError:  # cache not writable: a per-user temporary directory
        path = _build(Path(tempfile.gettempdir()) / f"tsgm-native-{os.getuid()}", cc, name)
    return _open(path)


def _open(path: Path) -> ctypes.CDLL:
    """Load a built step and check its ABI and struct layout."""
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as err:
        raise NativeUnavailable(f"cannot load {path}: {err}") from err
    lib.tsgm_path = str(path)
    lib.tsgm_graph_abi.restype = _i32
    if lib.tsgm_graph_abi() != ABI:
        raise NativeUnavailable(f"{path} has ABI {lib.tsgm_graph_abi()}, expected {ABI}")
    check_layout(lib, path)
    lib.tsgm_graph_step.restype = _i32
    lib.tsgm_graph_step.argtypes = [ctypes.POINTER(Config), ctypes.POINTER(State),
                                    ctypes.POINTER(Inputs), _ptr, _ptr]
    return lib


def ctypes_layout() -> list[tuple[str, int]]:
    """The struct layout this side assumes, in the order of graph_step.c's
    ``tsgm_graph_layout``: sizeof(Config), each Config field's offset, sizeof(State) and
    sizeof(Inputs)."""
    return ([("sizeof(Config)", ctypes.sizeof(Config))]
            + [(f"offsetof(Config, {name})", getattr(Config, name).offset)
               for name, _ in Config._fields_]
            + [("sizeof(State)", ctypes.sizeof(State)), ("sizeof(Inputs)", ctypes.sizeof(Inputs))])


def check_layout(lib: ctypes.CDLL, path: str | Path) -> None:
    """NativeUnavailable when the library's structs are not laid out as the ctypes mirror
    (a C struct changed without the Python side, or a compiler with another ABI), naming the
    first field that differs."""
    ours = ctypes_layout()
    theirs = (_i64 * 64)()
    lib.tsgm_graph_layout.restype = _i64
    lib.tsgm_graph_layout.argtypes = [_ptr, _i64]
    count = int(lib.tsgm_graph_layout(ctypes.addressof(theirs), len(theirs)))
    if count != len(ours):
        raise NativeUnavailable(f"{path}: its structs have {count} layout values, the ctypes "
                                f"mirror {len(ours)} (Config's fields differ)")
    for (what, expected), got in zip(ours, theirs[:count], strict=True):
        if got != expected:
            raise NativeUnavailable(f"{path}: {what} is {got} in C but {expected} in the ctypes "
                                    "mirror (tsgm/memory/native/__init__.py): change both")


def available() -> tuple[bool, str]:
    """Whether the C step can be used here, and if not why."""
    try:
        library()
    except NativeUnavailable as err:
        return False, str(err)
    return True, ""


def make_config(graph_config: GraphConfig, num_envs: int, image_dim: int, object_dim: int,
                tau_o: float) -> Config:
    """The C Config of a ``GraphConfig`` (``K`` is set per step by ``step``)."""
    c = graph_config
    return Config(
        B=num_envs, N=c.max_image_nodes, M=c.max_object_nodes, Kn=c.max_objects_per_node,
        Di=image_dim, Do=object_dim, K=0,
        # the float32 values the torch path's 0-dim threshold tensors hold
        tau_i=c.image_threshold, tau_o=tau_o, tau_co=c.co_threshold,
        co_memory=c.co_mode == "memory", co_in_double=False,
        empty_co_passes=c.empty_co_passes, neighbor_hops=c.neighbor_hops,
        num_candidates=c.num_candidates, max_neighbor_nodes=c.max_neighbor_nodes,
        connect_matched_objects=c.connect_matched_objects,
        relocalize_updates_current=c.relocalize_updates_current,
        replace_lru=c.capacity_policy == "replace_lru",
        feature_update=FEATURE_UPDATE_CODES[c.relocalize_feature_update],
    )


def step(config: Config, state: GraphState, f: Tensor, sims: Tensor, det_features: Tensor,
         det_categories: Tensor, det_scores: Tensor, det_mask: Tensor,
         active: Tensor | None) -> Tensor:
    """One step on ``state`` (a CPU ``GraphState`` of contiguous tensors in the dtypes of
    ``STATE_FIELDS``, updated in place). The inputs must be contiguous CPU tensors: ``f`` (B, Di)
    and ``sims`` (B, N) float32, detections (B, K[, Do]) float32 / long / float32 / bool,
    ``active`` (B,) bool or None. Returns the (B,) long event codes."""
    B, K = det_mask.shape
    expected = (("f", f, torch.float32, (B, config.Di)),
                ("sims", sims, torch.float32, (B, config.N)),
                ("det_features", det_features, torch.float32, (B, K, config.Do)),
                ("det_categories", det_categories, torch.long, (B, K)),
                ("det_scores", det_scores, torch.float32, (B, K)),
                ("det_mask", det_mask, torch.bool, (B, K)))
    if active is not None:
        expected += (("active", active, torch.bool, (B,)),)
    for name, x, dtype, shape in expected:  # the C side reads raw buffers of these sizes
        if x.dtype != dtype or tuple(x.shape) != shape or not x.is_contiguous() or x.is_cuda:
            raise ValueError(f"native.step: {name} must be a contiguous CPU {dtype} tensor of "
                             f"shape {shape}, got {x.dtype} {tuple(x.shape)} on {x.device}")
    config.K = K
    config.co_in_double = torch.get_default_dtype() == torch.float64
    cstate = State(*(getattr(state, name).data_ptr() for name, _ in STATE_FIELDS))
    inputs = Inputs(f.data_ptr(), sims.data_ptr(), det_features.data_ptr(),
                    det_categories.data_ptr(), det_scores.data_ptr(), det_mask.data_ptr(),
                    None if active is None else active.data_ptr())
    events = torch.empty(config.B, dtype=torch.long)
    bad = (ctypes.c_int64 * 2)()
    rc = library().tsgm_graph_step(config, cstate, inputs, events.data_ptr(), bad)
    if rc == -2:
        raise ValueError(non_finite_message(int(bad[0]), int(bad[1])))
    if rc != 0:
        raise MemoryError("graph step: out of memory for its scratch buffers")
    return events


NON_FINITE_INPUTS = ("image_features", "object_features of a valid detection",
                     "object_scores of a valid detection")


def non_finite_message(which: int, env: int) -> str:
    """The error for a NaN / inf input (both backends say the same)."""
    return (f"GraphBuilder.update: {NON_FINITE_INPUTS[which]} of env {env} is not finite "
            "(NaN or inf)")
