"""The MuJoCo world of the tabletop suite: one compiled model holding every catalogue object.

Compiling a model is cheap (~2 ms) but an offscreen renderer costs ~0.2 s, so each environment compiles ONE
model with all of `OBJECTS` and keeps it for its lifetime; an episode "uses" some of them by moving them
onto the table. Unused free bodies wait far outside the camera's view with gravity compensation on, put to
sleep by MuJoCo's sleep policy (they are not integrated at all, which makes a physics step ~5x cheaper),
and hidden from rendering by a geom group; unused receptacles (static bodies) are moved there too by editing
`model.body_pos`. Bodies in use never sleep, so their dynamics are exactly those of a model without the rest.

The end effector is a mocap body at the tool-centre point (TCP) between the fingertips, with a palm, a wrist
and two fingers drawn but not collided: the simplified grasp welds an object to the TCP instead of
squeezing it (see `cover.sim.env`). The weld of each object is an equality constraint, inactive until a
grasp; on attach its relative pose is set to the current one so the object does not jump.

Rendering is kept cheap: shadows off, no multisampling, one directional light, 32-px textures, coarse
tessellation of round primitives, and parked bodies left out of the drawn scene.
"""

from __future__ import annotations

import math

import numpy as np

from cover.sim import gl  # noqa: F401  (chooses MUJOCO_GL before mujoco is imported)
from cover.sim.objects import MOVABLE, OBJECTS, RECEPTACLES, ObjectSpec, Part

import mujoco  # isort: skip

CAMERA = "front"  # the fixed observation camera, front-above the table like Bridge's third-person view
TABLE_HALF = (0.36, 0.30)  # table top half extents (m); its surface is z = 0
FINGER_SPAN = (0.009, 0.036)  # finger centre offset from the TCP (m) when closed / fully open
_PARK = np.array([20.0, 20.0, 0.5])  # where unused bodies wait, far outside the camera's view
HIDDEN_GROUP = 4  # geom group of parked bodies; `render_options()` leaves it out of the drawn scene


def _fmt(values: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _geom_xml(part: Part, name: str, movable: bool, mass: float) -> str:
    attrs = [f'name="{name}"', f'type="{part.geom}"', f'size="{_fmt(part.size)}"', f'pos="{_fmt(part.pos)}"']
    if any(part.euler):
        attrs.append(f'euler="{_fmt(part.euler)}"')
    if part.material is not None:
        attrs.append(f'material="{part.material}"')
    else:
        attrs.append(f'rgba="{_fmt(part.rgba)}"')
    if movable:
        # condim 6 adds rolling friction, so balls and round fruit settle instead of rolling away
        attrs += [f'mass="{mass:.6g}"', 'condim="6"', 'friction="1.0 0.01 0.002"']
    return f"<geom {' '.join(attrs)}/>"


def part_volume(part: Part) -> float:
    """Volume (m^3) of one primitive."""
    s = part.size
    if part.geom == "box":
        return 8.0 * s[0] * s[1] * s[2]
    if part.geom == "sphere":
        return 4.0 / 3.0 * math.pi * s[0] ** 3
    if part.geom == "capsule":
        return math.pi * s[0] ** 2 * 2.0 * s[1] + 4.0 / 3.0 * math.pi * s[0] ** 3
    if part.geom == "cylinder":
        return math.pi * s[0] ** 2 * 2.0 * s[1]
    return 4.0 / 3.0 * math.pi * s[0] * s[1] * s[2]  # ellipsoid


def _body_xml(spec: ObjectSpec, index: int) -> str:
    movable = spec.kind == "object"
    park = _PARK + np.array([0.5 * index, 0.0, 0.0])
    # mass follows volume: an equal split would put half of a pepper's mass in its stem and tip it over
    volumes = [part_volume(p) for p in spec.parts]
    geoms = "\n".join(
        _geom_xml(p, f"{spec.name}/{i}", movable, spec.mass * v / sum(volumes))
        for i, (p, v) in enumerate(zip(spec.parts, volumes))
    )
    joint = f'<freejoint name="{spec.name}"/>' if movable else ""
    return f'<body name="{spec.name}" pos="{_fmt(park)}">{joint}\n{geoms}\n</body>'


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _camera_xyaxes(pos: np.ndarray, target: np.ndarray) -> str:
    back = pos - target  # a MuJoCo camera looks along its -z axis
    back = back / np.linalg.norm(back)
    x = np.cross(np.array([0.0, 0.0, 1.0]), back)
    x = x / np.linalg.norm(x)
    y = np.cross(back, x)
    return _fmt(np.concatenate([x, y]))


def build_scene_xml() -> str:
    """MJCF of the table, the camera, the gripper and every catalogue object (parked)."""
    cam_pos = np.array([0.0, -0.62, 0.80])
    cam_target = np.array([0.0, 0.0, 0.06])
    bodies = "\n".join(_body_xml(OBJECTS[n], i) for i, n in enumerate(MOVABLE + RECEPTACLES))
    welds = "\n".join(f'<weld name="grasp/{n}" body1="ee" body2="{n}" active="false" solref="0.02 1"/>' for n in MOVABLE)
    vis = 'contype="0" conaffinity="0" group="1"'
    return f"""
<mujoco model="cover_tabletop">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast" cone="elliptic" impratio="2"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8"/>
    <global offwidth="1024" offheight="1024" fovy="45"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.85 0.87 0.9" rgb2="0.55 0.58 0.62" width="32" height="32"/>
    <texture name="tex_towel_blue" type="2d" builtin="checker" rgb1="0.16 0.36 0.78" rgb2="0.55 0.7 0.95" width="32" height="32"/>
    <texture name="tex_towel_red" type="2d" builtin="checker" rgb1="0.78 0.16 0.16" rgb2="0.95 0.6 0.6" width="32" height="32"/>
    <texture name="tex_table" type="2d" builtin="flat" rgb1="0.74 0.66 0.55" mark="random" random="0.05" markrgb="0.68 0.6 0.5" width="32" height="32"/>
    <material name="towel_blue" texture="tex_towel_blue" texrepeat="4 4" specular="0"/>
    <material name="towel_red" texture="tex_towel_red" texrepeat="4 4" specular="0"/>
    <material name="table" texture="tex_table" texrepeat="6 6" specular="0.05"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 2" dir="0.2 0.4 -1" castshadow="false" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" rgba="0.35 0.36 0.38 1"/>
    <geom name="table" type="box" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.02" pos="0 0 -0.02" material="table"/>
    <camera name="{CAMERA}" pos="{_fmt(cam_pos)}" xyaxes="{_camera_xyaxes(cam_pos, cam_target)}" fovy="33"/>
    <body name="ee" mocap="true" pos="0 0 0.2">
      <geom name="ee/palm" type="box" size="0.012 0.048 0.008" pos="0 0 0.058" rgba="0.2 0.2 0.22 1" {vis}/>
      <geom name="ee/wrist" type="cylinder" size="0.02 0.03" pos="0 0 0.096" rgba="0.25 0.25 0.28 1" {vis}/>
      <geom name="ee/arm" type="capsule" size="0.016 0.08" pos="0 0.05 0.2" euler="-30 0 0" rgba="0.3 0.3 0.33 1" {vis}/>
      <geom name="ee/finger_left" type="box" size="0.007 0.004 0.026" pos="0 {FINGER_SPAN[1]} 0.026" rgba="0.15 0.15 0.16 1" {vis}/>
      <geom name="ee/finger_right" type="box" size="0.007 0.004 0.026" pos="0 {-FINGER_SPAN[1]} 0.026" rgba="0.15 0.15 0.16 1" {vis}/>
      <site name="tcp" size="0.004" rgba="1 0 0 0" group="5"/>
    </body>
    {bodies}
  </worldbody>
  <equality>
    {welds}
  </equality>
</mujoco>
"""


class Scene:
    """One compiled model + data with name-indexed handles on the bodies the suite moves."""

    def __init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_string(build_scene_xml())
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.body_id = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in OBJECTS}
        self.ee_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ee")
        self.ee_mocap = int(m.body_mocapid[self.ee_body])
        self.qpos_adr = {n: int(m.jnt_qposadr[m.body_jntadr[self.body_id[n]]]) for n in MOVABLE}
        self.dof_adr = {n: int(m.jnt_dofadr[m.body_jntadr[self.body_id[n]]]) for n in MOVABLE}
        self.weld_id = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp/{n}") for n in MOVABLE}
        self.fingers = (
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ee/finger_left"),
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ee/finger_right"),
        )
        self.park_pos = {n: m.body_pos[self.body_id[n]].copy() for n in OBJECTS}
        self.geoms = {n: np.flatnonzero(m.geom_bodyid == self.body_id[n]) for n in OBJECTS}
        self.tree_id = {n: int(m.body_treeid[self.body_id[n]]) for n in MOVABLE}
        m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
        self.active: tuple[str, ...] = ()

    def render_options(self) -> mujoco.MjvOption:
        """Scene options for `Renderer.update_scene` that leave parked bodies out."""
        opt = mujoco.MjvOption()
        opt.geomgroup[HIDDEN_GROUP] = 0
        return opt

    # ---- layout ----
    def reset(self, layout: dict[str, tuple[float, float, float]]) -> None:
        """Lay out `layout` ({name: (x, y, yaw)}) on the table, park every other body, welds off, gripper open.

        Static receptacles are moved before `mj_resetData`: with sleeping enabled MuJoCo computes the poses of
        static bodies there, not on every forward pass.
        """
        m, d = self.model, self.data
        unknown = [n for n in layout if n not in OBJECTS]
        if unknown:
            raise KeyError(f"unknown objects {unknown}")
        self.active = tuple(layout)
        for n in MOVABLE:  # the policy must be set before mj_resetData, which puts INIT trees to sleep
            policy = mujoco.mjtSleepPolicy.mjSLEEP_NEVER if n in layout else mujoco.mjtSleepPolicy.mjSLEEP_INIT
            m.tree_sleep_policy[self.tree_id[n]] = int(policy)
        for n in OBJECTS:
            m.geom_group[self.geoms[n]] = 0 if n in layout else HIDDEN_GROUP
        for n in RECEPTACLES:
            b = self.body_id[n]
            if n in layout:
                x, y, yaw = layout[n]
                m.body_pos[b] = (x, y, 0.0)
                m.body_quat[b] = _yaw_quat(yaw)
            else:
                m.body_pos[b] = self.park_pos[n]
                m.body_quat[b] = (1.0, 0.0, 0.0, 0.0)
        for n in MOVABLE:
            m.body_gravcomp[self.body_id[n]] = 0.0 if n in layout else 1.0
        mujoco.mj_resetData(m, d)
        for n in MOVABLE:
            a = self.qpos_adr[n]
            d.eq_active[self.weld_id[n]] = 0
            if n in layout:
                x, y, yaw = layout[n]
                d.qpos[a : a + 3] = (x, y, 0.0)
                d.qpos[a + 3 : a + 7] = _yaw_quat(yaw)
            else:
                d.qpos[a : a + 3] = self.park_pos[n]
                d.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
        self.set_fingers(1.0)

    def set_object_pose(self, name: str, pos: np.ndarray, quat: np.ndarray | None = None) -> None:
        """Teleport a free object (body origin `pos` (3,), `quat` (4,) wxyz) and zero its velocity."""
        a, v = self.qpos_adr[name], self.dof_adr[name]
        self.data.qpos[a : a + 3] = pos
        if quat is not None:
            self.data.qpos[a + 3 : a + 7] = quat
        self.data.qvel[v : v + 6] = 0.0
        self.model.body_gravcomp[self.body_id[name]] = 0.0
        mujoco.mj_forward(self.model, self.data)

    # ---- gripper ----
    def set_fingers(self, opening: float) -> None:
        """Draw the fingers at `opening` in [0, 1] (1 = fully open)."""
        span = FINGER_SPAN[0] + (FINGER_SPAN[1] - FINGER_SPAN[0]) * opening
        self.model.geom_pos[self.fingers[0], 1] = span
        self.model.geom_pos[self.fingers[1], 1] = -span

    def set_ee(self, pos: np.ndarray, quat: np.ndarray) -> None:
        self.data.mocap_pos[self.ee_mocap] = pos
        self.data.mocap_quat[self.ee_mocap] = quat

    def attach(self, name: str) -> None:
        """Weld `name` to the TCP at their current relative pose."""
        d = self.data
        ee_pos, ee_quat = d.mocap_pos[self.ee_mocap], d.mocap_quat[self.ee_mocap]
        b = self.body_id[name]
        inv = np.zeros(4)
        mujoco.mju_negQuat(inv, ee_quat)
        rel_pos = np.zeros(3)
        mujoco.mju_rotVecQuat(rel_pos, d.xpos[b] - ee_pos, inv)
        rel_quat = np.zeros(4)
        mujoco.mju_mulQuat(rel_quat, inv, d.xquat[b])
        eq = self.weld_id[name]
        # weld data: anchor (3, in body2), relpose of body2 in body1 (pos 3 + quat 4), torque scale (1)
        self.model.eq_data[eq, 0:3] = 0.0
        self.model.eq_data[eq, 3:6] = rel_pos
        self.model.eq_data[eq, 6:10] = rel_quat
        self.model.eq_data[eq, 10] = 1.0
        d.eq_active[eq] = 1

    def detach(self, name: str) -> None:
        self.data.eq_active[self.weld_id[name]] = 0

    # ---- privileged state ----
    def object_pos(self, name: str) -> np.ndarray:
        """Body origin (3,) in world coordinates (the centre of the object's base when it rests upright)."""
        return self.data.xpos[self.body_id[name]].copy()

    def object_quat(self, name: str) -> np.ndarray:
        return self.data.xquat[self.body_id[name]].copy()

    def object_rotation(self, name: str) -> np.ndarray:
        return self.data.xmat[self.body_id[name]].reshape(3, 3).copy()

    def object_com(self, name: str) -> np.ndarray:
        """Centre of mass (3,) in world coordinates."""
        return self.data.xipos[self.body_id[name]].copy()

    def object_speed(self, name: str) -> float:
        """Linear speed (m/s) of a free object; 0 for static receptacles."""
        if name not in self.dof_adr:
            return 0.0
        v = self.dof_adr[name]
        return float(np.linalg.norm(self.data.qvel[v : v + 3]))

    def project(self, points: np.ndarray, camera: str = CAMERA) -> np.ndarray:
        """World points (..., 3) -> (..., 2) image coordinates of `camera` in [-1, 1]: x to the right, y down
        (pixel-centre convention of `cover.policies.flow.coord_channels`; (-1, -1) is the top-left corner).

        Pinhole model of a MuJoCo camera: it looks along its local -z with local y up and a vertical field of
        view `cam_fovy`; the rendered images are square, so both axes share the focal length.
        """
        m, d = self.model, self.data
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam < 0:
            raise ValueError(f"the scene has no camera {camera!r}")
        points = np.asarray(points, dtype=np.float64)
        local = (points - d.cam_xpos[cam]) @ d.cam_xmat[cam].reshape(3, 3)  # rows: R^T (p - c)
        depth = -local[..., 2]
        if np.any(depth <= 0):
            raise ValueError("a point lies behind the camera; it has no image position")
        focal = 1.0 / math.tan(math.radians(float(m.cam_fovy[cam])) / 2.0)
        return np.stack([focal * local[..., 0] / depth, -focal * local[..., 1] / depth], axis=-1)

    def grasp_point(self, name: str) -> np.ndarray:
        """World position (3,) of the object's grasp point (its centre, `grasp_height` above the base)."""
        spec = OBJECTS[name]
        return self.object_pos(name) + self.object_rotation(name) @ np.array([0.0, 0.0, spec.grasp_height])
