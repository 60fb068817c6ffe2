"""One house at a time in MuJoCo: load by seed, place the agent, render its panorama."""

from __future__ import annotations

import math
from collections import OrderedDict

import mujoco  # noqa: E402  (after tsgm.sim.render, see its docstring)

from tsgm.sim.house import House, generate_house  # noqa: E402
from tsgm.sim.mjcf import CameraRig, house_to_mjcf  # noqa: E402
from tsgm.sim.render import Panorama, PanoramaRenderer  # first: imports torch before GL


class Simulator:
    """Keeps one GL context for the process and swaps house models in and out.

    Houses (with their navigation grids) are kept in a small LRU cache, so cycling through
    a split's episodes does not regenerate them; only the current one is a MuJoCo model.
    """

    def __init__(
        self,
        rig: CameraRig | None = None,
        agent_radius: float = 0.18,
        nav_resolution: float = 0.05,
        cache_size: int = 16,
        aliasing: str = "none",
    ) -> None:
        self.rig = rig or CameraRig()
        self.aliasing = aliasing  # generated houses: generate_house(..., aliasing=)
        self.agent_radius = agent_radius
        self.nav_resolution = nav_resolution
        self._houses: OrderedDict[int, House] = OrderedDict()
        self._given: dict[int, House] = {}  # hand-built houses (add_house): never evicted
        self._cache_size = cache_size
        self._renderer: PanoramaRenderer | None = None  # created lazily (GL context)
        self.house: House | None = None
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None

    def add_house(self, house: House) -> None:
        """Serve ``house`` for its seed instead of the generated house of that seed."""
        if self.house is not None and self.house.seed == house.seed:
            self.house = None  # the generated one is loaded: reload at the next load_house
        self._houses.pop(house.seed, None)
        self._given[house.seed] = house

    def get_house(self, seed: int) -> House:
        if seed in self._given:
            return self._given[seed]
        if seed in self._houses:
            self._houses.move_to_end(seed)
            return self._houses[seed]
        house = generate_house(
            seed, agent_radius=self.agent_radius, nav_resolution=self.nav_resolution,
            aliasing=self.aliasing,
        )
        self._houses[seed] = house
        if len(self._houses) > self._cache_size:
            self._houses.popitem(last=False)
        return house

    def load_house(self, seed: int) -> House:
        """Make house ``seed`` the current scene (no-op if it already is)."""
        if self.house is not None and self.house.seed == seed:
            return self.house
        house = self.get_house(seed)
        self.model = mujoco.MjModel.from_xml_string(house_to_mjcf(house, self.rig))
        self.data = mujoco.MjData(self.model)
        # camera poses of the model's initial agent pose, so render() is valid before any
        # set_pose (a fresh MjData has all-zero camera frames: no view axis to cull with)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        if self._renderer is None:
            self._renderer = PanoramaRenderer(self.rig)
        self._renderer.load(self.model)
        self.house = house
        return house

    def set_pose(self, x: float, y: float, heading: float) -> None:
        if self.data is None:
            raise RuntimeError("Simulator.set_pose() before load_house()")
        self.data.mocap_pos[0] = (x, y, 0.0)
        self.data.mocap_quat[0] = (math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2))
        # camera poses come from mj_camlight, not mj_kinematics alone
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def render(self) -> Panorama:
        if self._renderer is None or self.data is None:
            raise RuntimeError("Simulator.render() before load_house()")
        return self._renderer.render(self.data)

    def render_at(self, x: float, y: float, heading: float) -> Panorama:
        self.set_pose(x, y, heading)
        return self.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
