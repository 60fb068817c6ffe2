"""House -> MJCF text, with the agent's panoramic camera rig.

The agent is a mocap body carrying ``num_views`` cameras at ``camera_height``; moving it is a
pose write plus ``mj_kinematics``. Scene settings follow docs/rendering.md: no shadows, no
multisampling, coarse primitive tessellation, explicit near/far planes.

Panorama layout: view ``k`` looks at ``heading + pi - (k + 0.5) * 2pi / num_views``, so the
panorama runs from behind-left through straight ahead (centre columns) to behind-right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tsgm.sim.catalog import CEILING_RGB, MATERIALS
from tsgm.sim.house import WALL_HEIGHT, House

ZNEAR = 0.02  # metres
ZFAR = 40.0


@dataclass(frozen=True)
class CameraRig:
    """The panoramic camera: ``num_views`` pinhole views of ``width`` x ``height`` pixels, each
    ``hfov_deg`` wide horizontally (the paper: 12 x 30 deg, 64 high x 21 wide)."""

    num_views: int = 12
    width: int = 21
    height: int = 64
    hfov_deg: float = 30.0
    camera_height: float = 1.25

    def __post_init__(self) -> None:
        if self.num_views < 1 or self.width < 1 or self.height < 1:
            raise ValueError(f"camera rig needs positive views and pixels, got {self}")
        if not 0 < self.hfov_deg < 180:
            raise ValueError(f"hfov_deg must be in (0, 180), got {self.hfov_deg}")
        if not 0.1 < self.camera_height < WALL_HEIGHT - 0.05:
            raise ValueError(
                f"camera_height must be in (0.1, {WALL_HEIGHT - 0.05}) m, got {self.camera_height}"
            )

    @property
    def fovy_deg(self) -> float:
        """MuJoCo's fovy is vertical and pixels are square."""
        h = math.radians(self.hfov_deg)
        return math.degrees(2 * math.atan(math.tan(h / 2) * self.height / self.width))

    def view_yaw(self, k: int) -> float:
        """Yaw of view k relative to the agent's heading (radians)."""
        return math.pi - (k + 0.5) * 2 * math.pi / self.num_views

    @property
    def pano_width(self) -> int:
        return self.width * self.num_views


def _f(x: float) -> str:
    return f"{x:.4g}" if abs(x) >= 1e-4 else "0"


def _v(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def _quat_z(yaw: float) -> str:
    return _v(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def house_to_mjcf(house: House, rig: CameraRig | None = None) -> str:
    """MJCF text for ``house``; geom names encode what each geom is (see render.geom_labels)."""
    rig = rig or CameraRig()
    extent = max(house.width, house.height, 1.0)
    out: list[str] = []
    w = out.append
    w(f'<mujoco model="tsgm_house_{house.seed}">')
    w('  <compiler angle="radian"/>')
    w('  <option timestep="0.01" gravity="0 0 0"/>')
    w("  <visual>")
    w(f'    <global offwidth="{rig.pano_width}" offheight="{2 * rig.height}" fovy="45"/>')
    w('    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="2" numquads="1"/>')
    w(f'    <map znear="{_f(ZNEAR / extent)}" zfar="{_f(ZFAR / extent)}"/>')
    w('    <headlight ambient="0.35 0.35 0.35" diffuse="0.35 0.35 0.35" specular="0 0 0"/>')
    w("  </visual>")
    w(f'  <statistic extent="{_f(extent)}" center="{_v(house.width / 2, house.height / 2, 1.0)}"/>')
    w("  <asset>")
    for name, m in MATERIALS.items():
        if m.rgb2 is not None:
            w(
                f'    <texture name="tex_{name}" type="2d" builtin="checker" '
                'width="32" height="32" '
                f'rgb1="{_v(*m.rgb1)}" rgb2="{_v(*m.rgb2)}"/>'
            )
            w(
                f'    <material name="{name}" texture="tex_{name}" '
                f'texrepeat="{_v(m.texrepeat, m.texrepeat)}" '
                f'texuniform="true" specular="0.1"/>'
            )
        else:
            w(f'    <material name="{name}" rgba="{_v(*m.rgb1, 1.0)}" specular="0.05"/>')
    w("  </asset>")
    w("  <worldbody>")
    cx, cy = house.width / 2, house.height / 2
    w(
        f'    <light directional="true" castshadow="false" pos="{_v(cx, cy, 6)}" '
        'dir="0.3 0.2 -1" '
        'diffuse="0.55 0.55 0.55" specular="0 0 0"/>'
    )
    w(
        f'    <light directional="true" castshadow="false" pos="{_v(cx, cy, 6)}" '
        'dir="-0.3 -0.4 -1" '
        'diffuse="0.25 0.25 0.25" specular="0 0 0"/>'
    )
    for room in house.rooms:
        rx, ry = room.center
        hx, hy = (room.x1 - room.x0) / 2, (room.y1 - room.y0) / 2
        w(
            f'    <geom name="floor_{room.index}" type="box" pos="{_v(rx, ry, -0.01)}" '
            f'size="{_v(hx, hy, 0.01)}" material="{room.floor}"/>'
        )
    w(
        f'    <geom name="ceiling" type="box" pos="{_v(cx, cy, WALL_HEIGHT + 0.01)}" '
        f'size="{_v(cx, cy, 0.01)}" rgba="{_v(*CEILING_RGB, 1)}"/>'
    )
    for i, wall in enumerate(house.walls):
        w(
            f'    <geom name="wall_{i}" type="box" pos="{_v(*wall.center)}" '
            f'size="{_v(*wall.half)}" '
            f'material="{house.rooms[wall.room].wall}"/>'
        )
    for obj in house.objects:
        w(
            f'    <body name="obj_{obj.instance_id}" pos="{_v(*obj.position)}" '
            f'quat="{_quat_z(obj.yaw)}">'
        )
        for j, p in enumerate(obj.parts):
            euler = f' euler="{_v(*p.euler)}"' if any(p.euler) else ""
            w(
                f'      <geom name="obj_{obj.instance_id}_{j}" type="{p.shape}" pos="{_v(*p.pos)}" '
                f'size="{_v(*p.size)}" rgba="{_v(*p.rgba)}"{euler}/>'
            )
        w("    </body>")
    w('    <body name="agent" mocap="true" pos="0 0 0">')
    for k in range(rig.num_views):
        yaw = rig.view_yaw(k)
        # camera looks along its -z; x = right, y = up
        xaxis = (math.sin(yaw), -math.cos(yaw), 0.0)
        w(
            f'      <camera name="view_{k}" pos="{_v(0, 0, rig.camera_height)}" '
            f'xyaxes="{_v(*xaxis, 0, 0, 1)}" fovy="{_f(rig.fovy_deg)}"/>'
        )
    w("    </body>")
    w("  </worldbody>")
    w("</mujoco>")
    return "\n".join(out) + "\n"
