"""Panoramic RGB, depth and instance segmentation through MuJoCo's low-level render path.

One GL context and one ``MjrContext`` per process; all views of a step are drawn into one
offscreen buffer (RGB pass in the top half, segmentation pass - whose depth we keep - in the
bottom half) and read back with a single ``mjr_readPixels``. That is ~2x the stock
``mujoco.Renderer`` on CPU (docs/rendering.md has the measurements and pitfalls).

Pitfall handled here: importing triton (pulled in by torchvision) after a llvmpipe GL context
exists segfaults, so creating a renderer first imports torch/torchvision when they are
installed (set ``TSGM_PREIMPORT_TORCH=0`` to skip in processes that never import them).
"""

from __future__ import annotations

import importlib.util
import math
import os
from dataclasses import dataclass

import numpy as np

import tsgm.sim  # noqa: F401  (sets MUJOCO_GL / LP_NUM_THREADS before mujoco loads)

if os.environ.get("TSGM_PREIMPORT_TORCH", "1") != "0":
    for _mod in ("torch", "torchvision"):
        if importlib.util.find_spec(_mod) is not None:
            importlib.import_module(_mod)

import mujoco  # noqa: E402

from tsgm.sim.mjcf import CameraRig  # noqa: E402

_CULLED_GROUP = 5  # geom group that per-view frustum culling moves hidden geoms into
_current_context = None  # the GL context made current last in this process


@dataclass
class Panorama:
    rgb: np.ndarray  # (H, W*views, 3) uint8
    depth: np.ndarray  # (H, W*views) float32, metres along the view axis (z-depth)
    instance: np.ndarray  # (H, W*views) int32, object instance id, 0 = no object


def geom_instance_ids(model: mujoco.MjModel) -> np.ndarray:
    """Per geom: the object instance id encoded in its name ``obj_<id>_<part>``, else 0."""
    ids = np.zeros(model.ngeom, dtype=np.int32)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.startswith("obj_"):
            ids[g] = int(name.split("_")[1])
    return ids


class PanoramaRenderer:
    """Renders a :class:`CameraRig` panorama for the agent mocap body of a loaded house model.

    ``cull=True`` (default) draws in each view only the geoms whose bounding sphere reaches
    its frustum: MuJoCo draws every geom in every view otherwise, and on llvmpipe the cost is
    per geom, not per pixel. It rewrites ``model.geom_group`` (group 0 = drawn, 5 = culled)
    of the model it renders; the model is the renderer's to use for that.
    """

    def __init__(self, rig: CameraRig | None = None, cull: bool = True) -> None:
        self.rig = rig or CameraRig()
        self.cull = cull
        backend = mujoco.GLContext.__module__.rsplit(".", 1)[-1]
        if backend == "glfw" and not os.environ.get("DISPLAY"):
            raise RuntimeError(
                "MuJoCo picked the glfw GL backend, which needs a display: mujoco was imported "
                "before MUJOCO_GL was set. Import tsgm before mujoco, or export MUJOCO_GL=egl."
            )
        self._gl = mujoco.GLContext(self.rig.pano_width, 2 * self.rig.height)
        self.model: mujoco.MjModel | None = None
        self._ctx: mujoco.MjrContext | None = None
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._pert = mujoco.MjvPerturb()
        h, w = 2 * self.rig.height, self.rig.pano_width
        self._rgb = np.zeros((h, w, 3), dtype=np.uint8)
        self._depth = np.zeros((h, w), dtype=np.float32)
        self._full = mujoco.MjrRect(0, 0, w, h)

    def load(self, model: mujoco.MjModel) -> None:
        """Use ``model`` from now on (a new MjrContext, ~ms; the GL context is kept)."""
        if model.vis.global_.offwidth < self.rig.pano_width or (
            model.vis.global_.offheight < 2 * self.rig.height
        ):
            raise ValueError(
                "model offscreen buffer is smaller than the camera rig needs; "
                "build the MJCF with the same CameraRig"
            )
        ncam = model.ncam
        if ncam < self.rig.num_views:
            raise ValueError(f"model has {ncam} cameras, the rig needs {self.rig.num_views}")
        global _current_context
        self._gl.make_current()
        _current_context = self._gl
        if self._ctx is not None:
            self._ctx.free()
        self.model = model
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scn = mujoco.MjvScene(model, maxgeom=model.ngeom + 16)
        self._geom_instance = geom_instance_ids(model)
        extent = model.stat.extent
        self._near = model.vis.map.znear * extent
        self._far = model.vis.map.zfar * extent
        self._full_lut: np.ndarray | None = None
        self._rbound = model.geom_rbound.copy()
        self._half_fov = math.radians(self.rig.hfov_deg / 2 + 0.5)  # +0.5 deg: pixel margin
        self._opt.geomgroup[_CULLED_GROUP] = 0

    def _visible_geoms(self, data: mujoco.MjData) -> np.ndarray:
        """(views, ngeom) bool: geoms whose bounding sphere reaches into each view's frustum.

        Cameras are level, so a point is inside a view iff its *horizontal* bearing from the
        camera is within hfov/2 of the view axis; a bounding sphere of radius r at horizontal
        distance d spans +-asin(r/d) of bearing. The test is exact up to the margin, so culled
        renders are pixel-identical to full ones (tests/test_render.py checks it)."""
        pos = data.cam_xpos[: self.rig.num_views, :2]  # all views share one position
        axes = -data.cam_xmat[: self.rig.num_views].reshape(-1, 3, 3)[:, :2, 2]
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        rel = data.geom_xpos[None, :, :2] - pos[:, None, :]
        fwd = np.einsum("vgc,vc->vg", rel, axes)
        side = rel[..., 0] * axes[:, None, 1] - rel[..., 1] * axes[:, None, 0]
        dist = np.hypot(rel[..., 0], rel[..., 1])
        bearing = np.abs(np.arctan2(side, fwd))
        reach = np.arcsin(np.clip(self._rbound / np.maximum(dist, 1e-9), 0.0, 1.0))
        return (dist <= self._rbound) | (bearing <= self._half_fov + reach)

    def render(self, data: mujoco.MjData) -> Panorama:
        if self.model is None:
            raise RuntimeError("PanoramaRenderer.render() before load(model)")
        m, scn, ctx, rig = self.model, self._scn, self._ctx, self.rig
        global _current_context
        if _current_context is not self._gl:  # several renderers in one process
            self._gl.make_current()
            _current_context = self._gl
        flags = scn.flags
        seg, idc = mujoco.mjtRndFlag.mjRND_SEGMENT, mujoco.mjtRndFlag.mjRND_IDCOLOR
        visible = self._visible_geoms(data) if self.cull else None
        luts = []
        for k in range(rig.num_views):
            self._cam.fixedcamid = k
            if visible is not None:
                m.geom_group[:] = np.where(visible[k], 0, _CULLED_GROUP)
            # Update the scene per view: the headlight follows the camera (seams otherwise).
            mujoco.mjv_updateScene(
                m, data, self._opt, self._pert, self._cam, mujoco.mjtCatBit.mjCAT_ALL, scn
            )
            luts.append(self._segmentation_lut(visible[k] if visible is not None else None))
            x = k * rig.width
            flags[seg] = 0
            flags[idc] = 0
            mujoco.mjr_render(mujoco.MjrRect(x, rig.height, rig.width, rig.height), scn, ctx)
            flags[seg] = 1
            flags[idc] = 1
            mujoco.mjr_render(mujoco.MjrRect(x, 0, rig.width, rig.height), scn, ctx)
        flags[seg] = 0
        flags[idc] = 0
        mujoco.mjr_readPixels(self._rgb, self._depth, self._full, ctx)
        h, w = rig.height, rig.width
        # GL rows are bottom-up: the top half of the buffer (RGB pass) is rows h..2h
        rgb = self._rgb[2 * h - 1 : h - 1 : -1].copy()
        segc = self._rgb[h - 1 :: -1].astype(np.int32)
        segid = segc[..., 0] | (segc[..., 1] << 8) | (segc[..., 2] << 16)
        # one lookup for all views: view k's ids index its own slice of the stacked tables
        sizes = np.array([len(lut) for lut in luts])
        offsets = np.repeat(np.concatenate([[0], np.cumsum(sizes)[:-1]]), w)
        segid = np.minimum(segid, np.repeat(sizes - 1, w)) + offsets
        instance = np.concatenate(luts)[segid]
        zbuf = self._depth[h - 1 :: -1]
        near, far = self._near, self._far
        depth = (near / (1.0 - zbuf * (1.0 - near / far))).astype(np.float32)
        return Panorama(rgb=rgb, depth=depth, instance=instance)

    def _segmentation_lut(self, visible: np.ndarray | None) -> np.ndarray:
        """Segmentation colour id -> instance id for the scene just built.

        With IDCOLOR, scene geom i is drawn with id i + 1. The scene holds the enabled geoms in
        model order (verified by count; anything else takes the slow, exact path)."""
        scn = self._scn
        if visible is None and self._full_lut is not None:
            return self._full_lut
        idx = np.flatnonzero(visible) if visible is not None else np.arange(self.model.ngeom)
        if scn.ngeom == len(idx):
            lut = np.concatenate([[0], self._geom_instance[idx]]).astype(np.int32)
        else:
            lut = np.zeros(scn.ngeom + 1, dtype=np.int32)
            for i in range(scn.ngeom):
                g = scn.geoms[i]
                if g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                    lut[i + 1] = self._geom_instance[g.objid]
        if visible is None:
            self._full_lut = lut
        return lut

    def close(self) -> None:
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        # no module globals here (contextlib, mujoco): at interpreter exit they may already be
        # None, and the lookup itself would raise inside __del__
        try:  # noqa: SIM105 - contextlib.suppress is exactly the lookup that fails here
            self.close()
        except Exception:
            pass
