"""Panoramic rendering: depth against known geometry and MuJoCo ray casts, segmentation,
determinism, camera rig geometry."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from tsgm.sim.catalog import Part
from tsgm.sim.house import House, ObjectInstance, Room, _room_walls
from tsgm.sim.mjcf import CameraRig, house_to_mjcf
from tsgm.sim.render import PanoramaRenderer


def one_room_house(with_box: bool = False) -> House:
    """A 4 m x 3 m empty office (inner wall faces at x = 0.05 / 3.95, y = 0.05 / 2.95)."""
    room = Room(0, "office", 0.0, 0.0, 4.0, 3.0, floor="wood_light", wall="paint_white")
    objects = ()
    if with_box:
        box = ObjectInstance(
            instance_id=1,
            category="refrigerator",
            coco_id=82,
            room=0,
            position=(1.0, 2.4, 0.0),
            yaw=0.0,
            half_extent=(0.35, 0.3),
            height=1.8,
            parts=(Part("box", (0.0, 0.0, 0.9), (0.35, 0.3, 0.9), (0.9, 0.9, 0.9, 1.0)),),
        )
        objects = (box,)
    return House(
        seed=-1,
        generator_version=0,
        width=4.0,
        height=3.0,
        rooms=(room,),
        doors=(),
        walls=tuple(_room_walls(room, [])),
        objects=objects,
    )


def render(house: House, rig: CameraRig, x: float, y: float, heading: float):
    model = mujoco.MjModel.from_xml_string(house_to_mjcf(house, rig))
    data = mujoco.MjData(model)
    data.mocap_pos[0] = (x, y, 0.0)
    data.mocap_quat[0] = (math.cos(heading / 2), 0, 0, math.sin(heading / 2))
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    r = PanoramaRenderer(rig)
    r.load(model)
    pano = r.render(data)
    r.close()
    return model, data, pano


def test_rig_geometry_matches_the_paper():
    rig = CameraRig()
    assert (rig.num_views, rig.height, rig.width, rig.hfov_deg) == (12, 64, 21, 30.0)
    assert rig.pano_width == 252
    # portrait 64x21 views at 30 deg horizontal are ~78.5 deg vertical
    assert rig.fovy_deg == pytest.approx(78.5, abs=0.2)
    yaws = [math.degrees(rig.view_yaw(k)) for k in range(12)]
    assert yaws[5] == pytest.approx(15.0) and yaws[6] == pytest.approx(-15.0)


def test_depth_equals_known_distance_to_a_wall():
    rig = CameraRig()
    _, _, pano = render(one_room_house(), rig, 1.0, 1.5, heading=0.0)
    assert pano.rgb.shape == (64, 252, 3) and pano.rgb.dtype == np.uint8
    assert pano.depth.shape == (64, 252) and pano.depth.dtype == np.float32
    # view 5 looks 15 deg left of +x; its centre column sees the wall x = 3.95 at z-depth
    # D / cos(15 deg) for every row (z-depth of a vertical plane along a vertical image line)
    col = 5 * rig.width + rig.width // 2
    expected = (3.95 - 1.0) / math.cos(math.radians(15))
    wall_rows = slice(20, 44)  # clear of floor and ceiling
    np.testing.assert_allclose(pano.depth[wall_rows, col], expected, atol=0.01)
    # behind the agent (view 0 at +165 deg, i.e. 15 deg from -x): wall x = 0.05
    col0 = rig.width // 2
    np.testing.assert_allclose(
        pano.depth[wall_rows, col0], (1.0 - 0.05) / math.cos(math.radians(15)), atol=0.01
    )


def test_depth_and_segmentation_agree_with_mujoco_ray_casts():
    rig = CameraRig(height=63, width=21)  # odd sizes: a pixel centre on the optical axis
    model, data, pano = render(one_room_house(with_box=True), rig, 1.0, 1.0, heading=math.pi / 2)
    for k in range(rig.num_views):
        cam = k
        origin = data.cam_xpos[cam].copy()
        axis = -data.cam_xmat[cam].reshape(3, 3)[:, 2]
        geomid = np.zeros(1, np.int32)
        dist = mujoco.mj_ray(model, data, origin, axis, None, 1, -1, geomid)
        row, col = rig.height // 2, k * rig.width + rig.width // 2
        assert pano.depth[row, col] == pytest.approx(dist, abs=0.01)
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(geomid[0])) or ""
        expected_instance = int(name.split("_")[1]) if name.startswith("obj_") else 0
        assert pano.instance[row, col] == expected_instance


def test_segmentation_marks_the_object_and_nothing_else():
    rig = CameraRig()
    # facing +y from (1, 1): the refrigerator at (1, 2.4) is straight ahead
    _, _, pano = render(one_room_house(with_box=True), rig, 1.0, 1.0, heading=math.pi / 2)
    ids = set(np.unique(pano.instance).tolist())
    assert ids == {0, 1}
    cols = np.flatnonzero((pano.instance == 1).any(axis=0))
    centre = rig.pano_width / 2
    assert cols.min() < centre < cols.max()  # centred in the panorama
    # the front face is 1.4 m - 0.3 m = 1.1 m ahead along y
    fridge_depth = pano.depth[pano.instance == 1]
    assert fridge_depth.min() > 1.05 and fridge_depth.min() < 1.2


def test_same_pose_same_pixels(simulator, test_house):
    simulator.load_house(test_house.seed)
    x, y = test_house.rooms[0].center
    a = simulator.render_at(x, y, 0.3)
    simulator.render_at(x + 0.5, y, 1.0)
    b = simulator.render_at(x, y, 0.3)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.instance, b.instance)


def test_frustum_culling_is_pixel_identical(test_house):
    """Per-view culling only skips geoms outside a view: same pixels as drawing everything."""
    model = mujoco.MjModel.from_xml_string(house_to_mjcf(test_house))
    data = mujoco.MjData(model)
    culled, full = PanoramaRenderer(cull=True), PanoramaRenderer(cull=False)
    culled.load(model)
    full.load(model)
    rng = np.random.default_rng(3)
    points = test_house.navgrid.sample_navigable(rng, component=test_house.free_space, size=8)
    for x, y in points:
        heading = rng.uniform(-np.pi, np.pi)
        data.mocap_pos[0] = (x, y, 0.0)
        data.mocap_quat[0] = (math.cos(heading / 2), 0, 0, math.sin(heading / 2))
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        a = culled.render(data)
        model.geom_group[:] = 0  # undo the culled renderer's grouping
        b = full.render(data)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.instance, b.instance)
        np.testing.assert_array_equal(a.depth, b.depth)
    culled.close()
    full.close()


def test_wrong_gl_backend_gives_a_clear_error(tmp_path):
    import subprocess
    import sys

    code = ("import os; os.environ.pop('MUJOCO_GL', None); os.environ.pop('DISPLAY', None)\n"
            "import mujoco\nfrom tsgm.sim.render import PanoramaRenderer\nPanoramaRenderer()")
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120)
    assert res.returncode != 0
    assert "Import tsgm before mujoco, or export MUJOCO_GL=egl" in res.stderr


def test_a_freshly_loaded_house_renders_without_a_pose_and_culls_correctly(test_house):
    """Simulator.render() right after load_house: the cameras sit at the model's initial pose
    (not the all-zero frames of a fresh MjData, which gave zero view axes: a divide warning and
    a culling test on nan); the culled image equals the unculled one, with no warning."""
    import warnings

    from tsgm.sim.simulator import Simulator

    sim = Simulator()
    sim.add_house(test_house)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the old path warned: invalid value in divide
        sim.load_house(test_house.seed)
        culled = sim.render()
    full = PanoramaRenderer(cull=False)
    full.load(sim.model)
    sim.model.geom_group[:] = 0  # undo the culled renderer's grouping
    reference = full.render(sim.data)
    np.testing.assert_array_equal(culled.rgb, reference.rgb)
    np.testing.assert_array_equal(culled.depth, reference.depth)
    full.close()
    sim.close()


def test_interpreter_exit_with_a_live_renderer_prints_nothing(tmp_path):
    """A renderer still alive at interpreter exit is freed silently (its __del__ used to look
    up a module global that exit had already cleared, printing an AttributeError)."""
    import subprocess
    import sys

    code = ("import gymnasium as gym, tsgm.env\n"
            "e = gym.make('tsgm/ImageGoalNav-v0', split='test_mini')\n"
            "e.reset(seed=0)\ne.step(1)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Exception ignored" not in res.stderr and "Traceback" not in res.stderr
