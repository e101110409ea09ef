"""The gymnasium environment of the tabletop suite, controlled in the Bridge V2 convention.

Action (7,) float, one step = 0.2 s of physics (5 Hz, the Bridge control rate; 20 substeps of 10 ms):
  [0:3] Δx, Δy, Δz   TCP translation in metres per step, world frame; each clipped to ±`max_delta_pos` (0.05)
  [3:6] Δroll, Δpitch, Δyaw   change of the TCP's extrinsic XYZ Euler angles in rad per step, each clipped to
        ±`max_delta_rot` (0.25); roll and pitch stay within ±0.6 rad, yaw wraps to [-π, π)
  [6]   gripper   target opening in [0, 1] (clipped), 1 = open, 0 = closed, as in Bridge; < 0.5 counts as closed
The TCP moves linearly to its new pose over the step and is kept inside a workspace box above the table.
Out-of-range values are clipped (documented above); a wrong shape or a NaN/inf raises a ValueError.

Observation: {"image": (H, W, 3) uint8 from the fixed front camera (default 128×128),
              "state": (7,) float32 = TCP xyz (m), TCP roll/pitch/yaw (rad), gripper opening in [0, 1]}.
Info: "success" (from physics, see `cover.sim.success`), "task" (id), "instruction" (template), "objects"
(names in the scene), "target" (the object to move), "grasped" (name held or None), "ood", and "closed_near":
on a step whose command closes the gripper, the free object whose grasp point was horizontally nearest the TCP
then (grasped or not), else None; how episodes end is read from it (`cover.eval.closed_loop.episode_ending`).

Simplified grasp: the fingers are drawn but do not collide. When the gripper closes (the opening crosses 0.5
downwards) and an object's grasp point lies within `grasp_radius` horizontally and `grasp_height_tol`
vertically of the TCP, the nearest such object is welded to the TCP (an equality constraint at the current
relative pose) and follows it, colliding with the world as usual; opening the gripper (>= 0.5) releases it.
Closing away from every object grasps nothing; a closed gripper moved into an object does not pick it up.

Layouts are drawn from the episode seed (`reset(seed=...)`); the same seed gives bitwise-identical
observations. `env.unwrapped` exposes privileged state (object poses, grasp, `scene_objects`) for the scripted
expert, data labels and tests, and `snapshot()` / `restore()` for imagining futures from the current state.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cover.sim.layout import LayoutError, sample_layout
from cover.sim.objects import OBJECTS
from cover.sim.scene import CAMERA, Scene
from cover.sim.success import task_success
from cover.sim.tasks import TaskSpec, get_task, sample_training_task

import mujoco  # isort: skip  (after cover.sim.scene, which chose the OpenGL backend)

ACTION_DIM = 7
STATE_DIM = 7
TRAIN = "train"  # the `task` value that samples a training task every episode
WORKSPACE_LOW = np.array([-0.28, -0.24, 0.005])  # TCP position limits (m); z = 0 is the table surface
WORKSPACE_HIGH = np.array([0.28, 0.24, 0.30])
TILT_LIMIT = 0.6  # |roll|, |pitch| limit (rad)
HOME = np.array([0.0, 0.06, 0.20])  # TCP start position before jitter (m)
GRIPPER_CLOSED_BELOW = 0.5  # an opening below this counts as closed
TRAIN_LAYOUT_TRIES = 20  # training scenes drawn before giving up on fitting one on the table


@dataclass(frozen=True)
class EnvConfig:
    """How the tabletop environment simulates, renders and ends episodes."""

    image_size: int = 128  # H = W of the observation image (pixels)
    max_episode_steps: int = 50  # truncation horizon in steps (10 s at 5 Hz)
    control_hz: float = 5.0  # control rate; one step runs 1 / control_hz seconds of physics
    max_delta_pos: float = 0.05  # clip of |Δx|, |Δy|, |Δz| (m per step)
    max_delta_rot: float = 0.25  # clip of |Δroll|, |Δpitch|, |Δyaw| (rad per step)
    grasp_radius: float = 0.03  # horizontal reach of the simplified grasp (m)
    grasp_height_tol: float = 0.03  # vertical reach of the simplified grasp (m)
    home_jitter: float = 0.03  # uniform ± jitter of the start TCP position (m)
    terminate_on_success: bool = True  # end the episode on the first successful step
    render_observations: bool = True  # False leaves "image" all zeros (fast scripted rollouts)
    interpolation_segments: int = 4  # the TCP target moves in this many equal segments within a step

    def __post_init__(self) -> None:
        if self.image_size < 16 or self.image_size > 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {self.image_size}")
        if self.max_episode_steps < 1 or self.control_hz <= 0:
            raise ValueError("max_episode_steps must be >= 1 and control_hz > 0")


DEFAULT = EnvConfig()
BLIND = EnvConfig(render_observations=False)  # scripted-expert statistics without the rendering cost


# model fields the env and its scene change at run time (the rest of MjModel is fixed once compiled): the grasp
# welds' relative poses (`Scene.attach`), finger positions (`set_fingers`), gravity compensation of parked or
# teleported bodies, and what `Scene.reset` lays out (receptacle poses, hidden geoms, sleep policies)
MUTABLE_MODEL_FIELDS = ("eq_data", "geom_pos", "body_gravcomp", "body_pos", "body_quat", "geom_group", "tree_sleep_policy")


@dataclass
class EnvSnapshot:
    """Everything `TabletopEnv.step` depends on, copied: restore it and stepping continues bit-identically.

    `state` is MuJoCo's full integration state (`mj_getState` with `mjSTATE_INTEGRATION`: time, qpos, qvel,
    warm start, mocap pose, active welds, ...), a compact record to compare snapshots by. `restore` copies
    back the whole MjData (`data`) instead of calling `mj_setState`, because the env and the expert read
    quantities derived from the state *before* the last substep's integration (body poses `xpos`, `xquat`):
    `mj_setState` + `mj_forward` would recompute them one substep later, close but not bit-identical.
    """

    state: np.ndarray  # (mj_stateSize(mjSTATE_INTEGRATION),) float64
    data: Any  # mujoco.MjData copy
    model: dict[str, np.ndarray]  # copies of MUTABLE_MODEL_FIELDS
    env: dict[str, Any] = field(default_factory=dict)  # task, grasped, ee_pos, ee_rpy, opening, _steps, _success
    active: tuple[str, ...] = ()  # the scene's laid-out objects


def validate_action(action: Any) -> np.ndarray:
    """A (7,) float64 copy of `action`, or a ValueError naming what is wrong."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_DIM,):
        raise ValueError(
            f"action must have shape ({ACTION_DIM},) = (dx, dy, dz, droll, dpitch, dyaw, gripper), got shape {a.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"action has non-finite values at indices {bad.tolist()}: {a.tolist()}")
    return a


def rpy_to_quat(rpy: np.ndarray) -> np.ndarray:
    """(4,) wxyz quaternion of extrinsic XYZ Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = (float(v) / 2 for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class TabletopEnv(gym.Env):
    """Pick-and-place on a tabletop with a mocap gripper; one evaluation task, or the training mix."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        task: str | TaskSpec = TRAIN,
        config: EnvConfig = DEFAULT,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        """`task`: an evaluation id, a TaskSpec, or "train"; `overrides`: EnvConfig fields (e.g. image_size=64)."""
        config = replace(config, **overrides) if overrides else config
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        self._fixed_task = None if task == TRAIN else get_task(task)
        self.scene = Scene()
        dt = float(self.scene.model.opt.timestep)
        self._substeps = max(1, round(1.0 / (config.control_hz * dt)))
        seg = config.interpolation_segments
        if self._substeps % seg:
            raise ValueError(f"{self._substeps} physics substeps per step do not split into {seg} segments")
        s = config.image_size
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (s, s, 3), np.uint8),
                "state": spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
            }
        )
        lim_p, lim_r = config.max_delta_pos, config.max_delta_rot
        self.action_space = spaces.Box(
            low=np.array([-lim_p] * 3 + [-lim_r] * 3 + [0.0], np.float32),
            high=np.array([lim_p] * 3 + [lim_r] * 3 + [1.0], np.float32),
            dtype=np.float32,
        )
        self._renderer: mujoco.Renderer | None = None
        self._render_options = self.scene.render_options()
        self.task: TaskSpec = self._fixed_task or get_task("carrot_on_plate")
        self.grasped: str | None = None
        self.ee_pos = HOME.copy()
        self.ee_rpy = np.zeros(3)
        self.opening = 1.0
        self._steps = 0
        self._success = False
        self._closed_near: str | None = None
        # False: observations carry no camera image (all zeros) until it is set back; the closed loop turns it
        # off for the steps inside a chunk, whose images no decision reads (`cover.eval.closed_loop.image_switch`)
        self.observe_images = True

    # ---- gymnasium API ----
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        task = (options or {}).get("task", TRAIN if self._fixed_task is None else self._fixed_task)
        if task == TRAIN:
            # a sampled scene with several long objects may not fit the table: draw another (still seeded)
            for _ in range(TRAIN_LAYOUT_TRIES):
                self.task = sample_training_task(rng, confuser_share=float((options or {}).get("confusers", 0.0)))
                try:
                    layout = sample_layout(self.task, rng)
                    break
                except LayoutError:
                    continue
            else:
                raise LayoutError(f"no training scene fit the table in {TRAIN_LAYOUT_TRIES} draws")
        else:
            self.task = get_task(task)
            layout = sample_layout(self.task, rng)
        jitter = rng.uniform(-self.config.home_jitter, self.config.home_jitter, size=3)

        sc = self.scene
        sc.reset(layout)
        self.grasped = None
        self.opening = 1.0
        self.ee_pos = np.clip(HOME + jitter, WORKSPACE_LOW, WORKSPACE_HIGH)
        self.ee_rpy = np.zeros(3)
        sc.set_fingers(self.opening)
        sc.set_ee(self.ee_pos, rpy_to_quat(self.ee_rpy))
        mujoco.mj_forward(sc.model, sc.data)
        mujoco.mj_step(sc.model, sc.data, nstep=5)  # let contacts settle before the first frame
        self._steps = 0
        self._success = task_success(self.task, sc, None)
        self._closed_near = None
        return self._observation(), self._info()

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        a = validate_action(action)
        cfg, sc = self.config, self.scene
        dpos = np.clip(a[0:3], -cfg.max_delta_pos, cfg.max_delta_pos)
        drot = np.clip(a[3:6], -cfg.max_delta_rot, cfg.max_delta_rot)
        opening = float(np.clip(a[6], 0.0, 1.0))

        # grasp events happen where the gripper is when the command arrives
        closing_now = opening < GRIPPER_CLOSED_BELOW <= self.opening
        free = self._free_objects() if closing_now else []
        self._closed_near = self._nearest(free)
        if self.grasped is None and closing_now:
            self.grasped = self._graspable(free)
            if self.grasped is not None:
                sc.attach(self.grasped)
        elif self.grasped is not None and opening >= GRIPPER_CLOSED_BELOW:
            sc.detach(self.grasped)
            self.grasped = None
        self.opening = opening
        sc.set_fingers(opening)

        start_pos, start_rpy = self.ee_pos, self.ee_rpy
        end_pos = np.clip(start_pos + dpos, WORKSPACE_LOW, WORKSPACE_HIGH)
        end_rpy = start_rpy + drot
        end_rpy[:2] = np.clip(end_rpy[:2], -TILT_LIMIT, TILT_LIMIT)
        seg = cfg.interpolation_segments
        for k in range(1, seg + 1):
            f = k / seg
            sc.set_ee(start_pos + f * (end_pos - start_pos), rpy_to_quat(start_rpy + f * (end_rpy - start_rpy)))
            mujoco.mj_step(sc.model, sc.data, nstep=self._substeps // seg)
        end_rpy[2] = wrap_angle(end_rpy[2])
        self.ee_pos, self.ee_rpy = end_pos, end_rpy
        self._steps += 1

        self._success = task_success(self.task, sc, self.grasped)
        terminated = self._success and cfg.terminate_on_success
        truncated = self._steps >= cfg.max_episode_steps and not terminated
        return self._observation(), float(self._success), terminated, truncated, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._render_image()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer_finalizer()
            self._renderer = None

    # ---- privileged state (for the scripted expert, tests and evaluation) ----
    @property
    def success(self) -> bool:
        return self._success

    @property
    def elapsed_steps(self) -> int:
        """Steps taken since the last reset."""
        return self._steps

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), quaternion wxyz (4,)) of the object's body origin."""
        return self.scene.object_pos(name), self.scene.object_quat(name)

    def object_positions(self) -> np.ndarray:
        """(6,) float32 world positions (m) of the target's grasp point and the receiver's support centre.

        Privileged labels, recorded next to each frame of generated data (`POSITIONS_KEY`) so a policy can be
        taught *where* the named objects are; never part of the observation.
        """
        receiver = OBJECTS[self.task.receptacle]
        support = self.scene.object_pos(self.task.receptacle) + np.array([0.0, 0.0, receiver.support_height])
        return np.concatenate([self.scene.grasp_point(self.task.target), support]).astype(np.float32)

    def image_keypoints(self, positions: np.ndarray | None = None) -> np.ndarray:
        """(4,) float32 image coordinates in [-1, 1] of the `object_positions` points (or of `positions`, a
        (6,) result of it already at hand) in the observation camera: [target_x, target_y, receiver_x,
        receiver_y] (x right, y down); recorded as `KEYPOINTS_KEY`."""
        points = self.object_positions() if positions is None else np.asarray(positions)
        return self.scene.project(points.reshape(2, 3)).reshape(-1).astype(np.float32)

    def scene_objects(self) -> np.ndarray:
        """(len(OBJECTS) + 1, 6) float32 privileged scene label: one row per `OBJECTS` entry in catalogue order,
        then the gripper TCP; each row [present (1/0), image x, image y, world x, y, z].

        The point is the grasp point of a graspable object (kind "object", blocks included), the support
        centre of a receptacle, `ee_pos` for the gripper; image x, y in [-1, 1] (x right, y down) in the
        observation camera (`Scene.project`). Objects not in the scene are all-zero rows. A training label
        like `object_positions`, never an observation.
        """
        present = [i for i, name in enumerate(OBJECTS) if name in self.task.objects]
        names = list(OBJECTS)
        points = [self._label_point(names[i]) for i in present] + [self.ee_pos]
        world = np.asarray(points, np.float64)  # (P + 1, 3)
        out = np.zeros((len(OBJECTS) + 1, 6), np.float32)
        rows = present + [len(OBJECTS)]
        out[rows, 0] = 1.0
        out[rows, 1:3] = self.scene.project(world)
        out[rows, 3:6] = world
        return out

    def _label_point(self, name: str) -> np.ndarray:
        """The labelled point of an object: grasp point if graspable, else the receptacle's support centre."""
        spec = OBJECTS[name]
        if spec.kind == "object":
            return self.scene.grasp_point(name)
        return self.scene.object_pos(name) + np.array([0.0, 0.0, spec.support_height])

    def set_object_pose(self, name: str, pos: Any, quat: Any | None = None) -> None:
        """Teleport a free object in the current episode (tests, hand-made scenarios); releases it if held."""
        if name not in self.task.objects or OBJECTS[name].kind != "object":
            raise ValueError(f"{name!r} is not a free object of task {self.task.id!r} (objects: {self.task.objects})")
        if self.grasped == name:
            self.scene.detach(name)
            self.grasped = None
        self.scene.set_object_pose(name, np.asarray(pos, float), None if quat is None else np.asarray(quat, float))
        self._success = task_success(self.task, self.scene, self.grasped)

    # ---- snapshot / restore (privileged: imagined rollouts, counterfactual labels, oracle diagnostics) ----
    def snapshot(self, reuse: EnvSnapshot | None = None) -> EnvSnapshot:
        """A copy of the full simulation state; `restore` it to continue exactly from here.

        `reuse`: an earlier snapshot of this env to overwrite instead of allocating a new MjData (about 1 ms,
        more than a step), for loops that snapshot again and again.
        """
        m, d = self.scene.model, self.scene.data
        size = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION)
        fresh = reuse is None or reuse.state.shape != (size,)
        state = np.empty(size) if fresh else reuse.state
        mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        data = mujoco.MjData(m) if fresh else reuse.data
        mujoco.mj_copyData(data, m, d)
        attrs = {
            "task": self.task,
            "grasped": self.grasped,
            "ee_pos": self.ee_pos.copy(),
            "ee_rpy": self.ee_rpy.copy(),
            "opening": self.opening,
            "_steps": self._steps,
            "_success": self._success,
        }
        model = {name: getattr(m, name).copy() for name in MUTABLE_MODEL_FIELDS}
        return EnvSnapshot(state=state, data=data, model=model, env=attrs, active=self.scene.active)

    def restore(self, snap: EnvSnapshot) -> None:
        """Put the simulation back to `snap` (taken from this env); the snapshot stays valid for further restores."""
        if not isinstance(snap, EnvSnapshot):
            raise TypeError(f"restore needs an EnvSnapshot from TabletopEnv.snapshot(), got {type(snap).__name__}")
        m, d = self.scene.model, self.scene.data
        if snap.state.shape != (mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION),):
            raise ValueError("the snapshot was taken from another model; restore it into the env it came from")
        for name, value in snap.model.items():
            getattr(m, name)[...] = value
        mujoco.mj_copyData(d, m, snap.data)
        self.task = snap.env["task"]
        self.grasped = snap.env["grasped"]
        self.ee_pos = snap.env["ee_pos"].copy()
        self.ee_rpy = snap.env["ee_rpy"].copy()
        self.opening = snap.env["opening"]
        self._steps = snap.env["_steps"]
        self._success = snap.env["_success"]
        self.scene.active = snap.active

    # ---- internals ----
    def _free_objects(self) -> list[tuple[float, float, str]]:
        """(horizontal, vertical distance of its grasp point from the TCP, name) of each free object, in scene order."""
        out = []
        for name in self.task.objects:
            if OBJECTS[name].kind == "object":
                g = self.scene.grasp_point(name)
                out.append((math.hypot(g[0] - self.ee_pos[0], g[1] - self.ee_pos[1]), abs(g[2] - self.ee_pos[2]), name))
        return out

    @staticmethod
    def _nearest(free: list[tuple[float, float, str]]) -> str | None:
        """Of `_free_objects()`, the one horizontally nearest the TCP, however far (first on a tie; None if none)."""
        near = min(free, key=lambda o: o[0], default=None)
        return None if near is None else near[2]

    def _graspable(self, free: list[tuple[float, float, str]]) -> str | None:
        """Of `_free_objects()`, the horizontally nearest within the grasp reach (first on a tie), or None."""
        cfg = self.config
        return self._nearest([o for o in free if o[0] <= cfg.grasp_radius and o[1] <= cfg.grasp_height_tol])

    def _render_image(self) -> np.ndarray:
        s = self.config.image_size
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.scene.model, s, s)
            # closed at garbage collection or interpreter exit at the latest, while OpenGL is still importable
            self._renderer_finalizer = weakref.finalize(self, self._renderer.close)
        self._renderer.update_scene(self.scene.data, camera=CAMERA, scene_option=self._render_options)
        return self._renderer.render()

    def _observation(self) -> dict[str, np.ndarray]:
        s = self.config.image_size
        render = self.config.render_observations and self.observe_images
        image = self._render_image() if render else np.zeros((s, s, 3), np.uint8)
        state = np.concatenate([self.ee_pos, self.ee_rpy, [self.opening]]).astype(np.float32)
        return {"image": image, "state": state}

    def _info(self) -> dict[str, Any]:
        return {
            "success": self._success,
            "task": self.task.id,
            "instruction": self.task.instruction,
            "objects": self.task.objects,
            "target": self.task.target,
            "grasped": self.grasped,
            "closed_near": self._closed_near,
            "ood": self.task.ood,
        }
