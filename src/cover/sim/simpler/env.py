"""`SimplerEnv`: a SIMPLER Bridge task (ManiSkill 3) behind the same gymnasium contract as `cover.sim.env`.

Observation {"image": (H, W, 3) uint8, "state": (7,) float32}; info "success" (SIMPLER's own check), "task",
"instruction", "objects", "target" (the object to move: the task's source model), "grasped" (the movable object
the fingers hold, by ManiSkill's contact test, or None), "closed_near" (on a step whose command closes the gripper,
the movable object horizontally nearest the end effector then, else None), "ood"; the last three are what
`cover.eval.closed_loop.episode_ending` reads, as in the embedded suite. 7-D Bridge action at 5 Hz (paper §4.3: the visual-matching setup, the
real background overlay green-screened behind the simulated robot and objects):

  [0:3] Δx, Δy, Δz   end-effector target translation (m per step) in the robot base frame, each clipped to
        ±`max_delta_pos`; the state's xyz is in the same frame, so a policy's Δ and state agree
  [3:6] Δroll, Δpitch, Δyaw   (rad per step, clipped to ±`max_delta_rot`), turned into the axis-angle ManiSkill's
        `arm_pd_ee_target_delta_pose_align2` controller takes, as SimplerEnv does for Bridge policies
  [6]   gripper   target opening in [0, 1], 1 = open (Bridge); >= 0.5 sends SIMPLER's "open" (+1), else "close" (-1)

State: end-effector position (m) and extrinsic XYZ Euler angles (rad) in the base frame, gripper opening in [0, 1]
from the finger joints. The camera renders at `camera_width` × `camera_height` (SIMPLER: 640 × 480) and the frame
is resized to `image_size` squared, as Bridge policies resize theirs.

`reset(seed=s)` plays SIMPLER episode configuration `s % num_configs` (positions × orientations; `options=
{"episode_id": k}` picks one directly). The ManiSkill asset root must be laid out first
(`cover.sim.simpler.assets`); ManiSkill reads it from $MS_ASSET_DIR at import, so one process uses one root.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cover.sim.simpler import assets as sa
from cover.sim.simpler.tasks import SimplerTask, get_simpler_task, model_json

CONTROL_MODE = "arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos"
CAMERA = "3rd_view_camera"
GRIPPER_CLOSED_Q, GRIPPER_OPEN_Q = 0.015, 0.037  # finger joint positions (m) of SIMPLER's gripper controller
GRIPPER_OPEN_FROM = 0.5  # a commanded opening at or above this is SIMPLER's "open"
FIXED_CATEGORIES = ("receiver", "fixture")  # `tasks.MODELS` categories no episode ending counts as grasped
STATE_DIM = 7
# SIMPLER's Bridge camera (a Logitech C920 at 640 × 480); other resolutions scale it, so the view stays the same
BRIDGE_INTRINSIC = np.array([[623.588, 0, 319.501], [0, 623.588, 239.545], [0, 0, 1]])
BRIDGE_RESOLUTION = (640, 480)


def camera_intrinsic(width: int, height: int) -> np.ndarray:
    """(3, 3) intrinsic of the Bridge camera rendered at width × height (pixel centres kept aligned)."""
    sx, sy = width / BRIDGE_RESOLUTION[0], height / BRIDGE_RESOLUTION[1]
    k = BRIDGE_INTRINSIC.copy()
    k[0, 0], k[1, 1] = k[0, 0] * sx, k[1, 1] * sy
    k[0, 2], k[1, 2] = (k[0, 2] + 0.5) * sx - 0.5, (k[1, 2] + 0.5) * sy - 0.5
    return k


@dataclass(frozen=True)
class SimplerConfig:
    """How a SIMPLER task is built, rendered and ended."""

    assets: str = ""  # ManiSkill asset root; "" = $MS_ASSET_DIR, else ~/.maniskill
    image_size: int = 128  # H = W of the observation image (the camera frame resized)
    camera_width: int = 160  # rendered camera frame (SIMPLER renders 640 × 480; the overlay is resized to it)
    camera_height: int = 120
    max_episode_steps: int = 0  # truncation horizon; 0 = SIMPLER's (60 steps, the sink task 120)
    max_delta_pos: float = 0.05  # clip of |Δx|, |Δy|, |Δz| (m per step), as the embedded suite
    max_delta_rot: float = 0.25  # clip of |Δroll|, |Δpitch|, |Δyaw| (rad per step)
    terminate_on_success: bool = True  # end the episode on the first successful step
    overlay: bool = True  # the real background overlay (visual matching); False renders the bare scene
    render_observations: bool = True  # False skips the camera (fast scripted statistics; "image" all zeros)
    # rebuild the ManiSkill scene at every reset (about 0.25 s here): SIMPLER settles the new episode's objects with
    # the robot where the last episode left it, and PhysX keeps contact state across resets, so without it an
    # episode departs by millimetres to centimetres with whatever the env ran before (a paired comparison would
    # depend on which worker ran which rollout; even a just-built scene's first episode differs from a rebuilt
    # one); with it an episode depends on its seed alone
    fresh_episodes: bool = True

    def __post_init__(self) -> None:
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {self.image_size}")
        if self.camera_width < 16 or self.camera_height < 16:
            raise ValueError(f"camera size must be >= 16 pixels, got {self.camera_width} × {self.camera_height}")


DEFAULT = SimplerConfig()


def use_asset_root(assets: str | Path | None) -> Path:
    """Point ManiSkill at the asset root before it is imported; an error if it was imported with another one."""
    root = sa.resolve_root(assets)
    import sys

    if "mani_skill" in sys.modules:
        current = Path(sys.modules["mani_skill"].ASSET_DIR).resolve()
        if current != (root / "data").resolve():
            raise ValueError(
                f"ManiSkill was imported with asset root {current.parent}, not {root}; one process uses one root "
                "(set MS_ASSET_DIR before anything imports mani_skill)"
            )
    else:
        os.environ["MS_ASSET_DIR"] = str(root)
        os.environ["MS_SKIP_ASSET_DOWNLOAD_PROMPT"] = "0"  # never download: missing assets are our error, not a prompt
    return root


GRIPPER_DOWN = np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0])  # wxyz: +90° about y, the gripper pointing down


def ee_rpy(quat: np.ndarray) -> np.ndarray:
    """(3,) extrinsic XYZ Euler angles of the end effector's rotation away from pointing straight down.

    Measured from `GRIPPER_DOWN` rather than from the base axes, whose Euler angles are singular at SIMPLER's
    near-vertical start pose; the controller composes Δ rotations on the same side (q' = Δq · q), so small Δrpy
    actions change these angles by about Δrpy.
    """
    from transforms3d.euler import quat2euler
    from transforms3d.quaternions import qinverse, qmult

    return np.asarray(quat2euler(qmult(quat, qinverse(GRIPPER_DOWN)), "sxyz"))


def _rpy_to_axangle(rpy: np.ndarray) -> np.ndarray:
    from transforms3d.euler import euler2axangle

    axis, angle = euler2axangle(*rpy, "sxyz")
    return np.asarray(axis) * angle


@contextlib.contextmanager
def _quiet_rebuild(active: bool) -> Iterator[None]:
    """Silence ManiSkill's build-time warnings (actor builders without an initial pose, which SIMPLER's scenes
    set right after) for a scene rebuilt at reset: they were printed once when the env was built."""
    if not active:
        yield
        return
    from mani_skill.utils.logging_utils import logger

    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


class SimplerEnv(gym.Env):
    """One SIMPLER Bridge task (or an OOD / training scene of `cover.sim.simpler.tasks`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, task: str | SimplerTask, config: SimplerConfig = DEFAULT, render_mode: str | None = None,
                 **overrides: Any) -> None:
        """`task`: a `simpler/...` id or a SimplerTask; `overrides`: SimplerConfig fields (e.g. image_size=64)."""
        from cover.sim.env import validate_action

        config = replace(config, **overrides) if overrides else config
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task = get_simpler_task(task)
        self.config = config
        self.render_mode = render_mode
        self._validate = validate_action
        sa.check_assets(sa.resolve_root(config.assets), _required(self.task))  # before ManiSkill is imported
        use_asset_root(config.assets)
        self.ms = self._make(self.task, config)
        self.base = self.ms.unwrapped
        # SIMPLER keeps the overlay images in a class-level dict: give this env its own, so envs of other tasks or
        # resolutions in the same process cannot swap them
        self.base._rgb_overlay_images = dict(self.base._rgb_overlay_images or {})
        self.num_configs = len(self.base.xyz_configs) * len(self.base.quat_configs)
        self.max_episode_steps = config.max_episode_steps or self.task.max_episode_steps
        s = config.image_size
        self.observation_space = spaces.Dict(
            {"image": spaces.Box(0, 255, (s, s, 3), np.uint8), "state": spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)}
        )
        p, r = config.max_delta_pos, config.max_delta_rot
        self.action_space = spaces.Box(
            np.array([-p] * 3 + [-r] * 3 + [0.0], np.float32), np.array([p] * 3 + [r] * 3 + [1.0], np.float32), dtype=np.float32
        )
        self._steps = 0
        self._success = False
        self._frame: np.ndarray | None = None
        self._commanded_open = True  # the last gripper command (episodes start open)
        self._closed_near: str | None = None
        # False: steps skip ManiSkill's camera pass and observations carry no image (all zeros) until it is set
        # back; the closed loop turns it off inside a chunk (`cover.eval.closed_loop.image_switch`)
        self.observe_images = True
        self._grasped_at_restore: dict[str, bool] | None = None  # contact-derived grasps a `restore` carries over
        self.episode_id = 0

    @staticmethod
    def _make(task: SimplerTask, cfg: SimplerConfig) -> Any:
        import mani_skill.envs  # noqa: F401  (registers SIMPLER's environments)

        from cover.sim.simpler import scenes

        kwargs: dict[str, Any] = dict(
            obs_mode="rgb+segmentation",
            control_mode=CONTROL_MODE,
            sim_backend="cpu",
            render_backend="cpu",
            num_envs=1,
            # ManiSkill keeps a camera's intrinsic when only its size changes (a crop): scale it as well
            sensor_configs={CAMERA: dict(width=cfg.camera_width, height=cfg.camera_height,
                                         intrinsic=camera_intrinsic(cfg.camera_width, cfg.camera_height))},
            max_episode_steps=10**6,  # the horizon is ours (`max_episode_steps`)
        )
        if task.env_id == scenes.SCENE_ENV:
            scenes.register()
            kwargs.update(scene_kwargs(task, task.layouts, task.layout_seed))
        env = gym.make(task.env_id, **kwargs)
        if not cfg.overlay:
            env.unwrapped.rgb_overlay_mode = "none"
        return env

    # ---- gymnasium API ----
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        if "episode_id" in options:
            self.episode_id = int(options["episode_id"]) % self.num_configs
        elif seed is not None:
            self.episode_id = int(seed) % self.num_configs
        else:
            self.episode_id = int(self.np_random.integers(self.num_configs))
        ms_options: dict[str, Any] = {"episode_id": self.episode_id}
        if self.config.fresh_episodes:
            ms_options["reconfigure"] = True
        with _quiet_rebuild(self.config.fresh_episodes):
            obs, info = self.ms.reset(seed=seed, options=ms_options)
        self._steps = 0
        self._success = bool(_np(info.get("success", False)).reshape(-1)[0]) if "success" in info else False
        self._commanded_open, self._closed_near = True, None
        self._grasped_at_restore = None
        return self._observation(obs), self._info(info)

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        cfg = self.config
        ms_action = self._ms_action(action)
        # like the embedded suite, a close is judged where the gripper is when the command arrives
        opening = ms_action[6] > 0
        self._closed_near = self.nearest_movable() if self._commanded_open and not opening else None
        self._commanded_open = bool(opening)
        self._grasped_at_restore = None
        if self.observe_images and cfg.render_observations:
            obs, _, _, _, info = self.ms.step(ms_action)
        else:  # ManiSkill's step without its observation and reward: the same action, step count and evaluation
            self.base._step_action(ms_action)
            self.base._elapsed_steps += 1
            obs, info = None, self.base.get_info()
        self._steps += 1
        self._success = bool(_np(info["success"]).reshape(-1)[0])
        terminated = self._success and cfg.terminate_on_success
        truncated = self._steps >= self.max_episode_steps and not terminated
        return self._observation(obs), float(self._success), terminated, truncated, self._info(info)

    def render(self) -> np.ndarray | None:
        return self._frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self.ms.close()

    # ---- snapshot / restore (privileged: the oracle row's imagined expert chunk) ----
    def snapshot(self) -> dict[str, Any]:
        """What the next step depends on, copied: ManiSkill's sim state (actor and articulation poses and
        velocities, joint positions), the arm controller's accumulated target pose, ManiSkill's step counter,
        SIMPLER's grasp counter and episode stats, this wrapper's own step count, success and frame, and which
        objects the gripper holds (SIMPLER's `is_grasping` reads PhysX contacts, which a restored env only has
        again after its next step)."""
        b = self.base
        state = b.get_state_dict()  # includes "controller": {"arm": {"target_pose": ...}}
        return {
            "grasped": {m: self.is_grasped(m) for m in b.objs},
            "state": copy.deepcopy(state),
            "elapsed": copy.deepcopy(b._elapsed_steps),
            "consecutive_grasp": copy.deepcopy(getattr(b, "consecutive_grasp", None)),
            "episode_stats": copy.deepcopy(getattr(b, "episode_stats", None)),
            "wrapper": copy.deepcopy((self._steps, self._success, self._frame, self._commanded_open, self._closed_near)),
        }

    def restore(self, snap: dict[str, Any]) -> None:
        """Set the env to a `snapshot()` (of this env or another of the same task; the snapshot stays reusable).

        Poses, velocities, joint positions and controller targets come back exactly; PhysX's contact warm-start
        state does not, so a restored env in contact departs from the original within a step (an object's angular
        velocity 0.26 vs 1.37 rad/s after one step of a grasp); `imagine_simpler_chunk` looks ahead in a separate
        env instead. Nor do its contacts, so until the next step `is_grasped` answers from the snapshot."""
        b = self.base
        state = copy.deepcopy(snap["state"])
        controller = state.pop("controller", None)
        b.set_state_dict(state)
        if controller:  # ManiSkill's set_state_dict leaves the controller alone
            b.agent.set_controller_state(controller)
        b._elapsed_steps = copy.deepcopy(snap["elapsed"])
        if snap["consecutive_grasp"] is not None:
            b.consecutive_grasp = copy.deepcopy(snap["consecutive_grasp"])
        if snap["episode_stats"] is not None:
            b.episode_stats = copy.deepcopy(snap["episode_stats"])
        self._steps, self._success, self._frame, self._commanded_open, self._closed_near = copy.deepcopy(snap["wrapper"])
        self._grasped_at_restore = dict(snap["grasped"])  # until the next step computes contacts again

    def step_unobserved(self, action: Any) -> None:
        """Advance the physics by one action without rendering, evaluating success or counting the step: the
        scripted expert's look-ahead in a shadow env (it reads poses and contacts only)."""
        self._grasped_at_restore = None
        self.base._step_action(self._ms_action(action))

    # ---- privileged state (scripted expert, data labels, tests) ----
    @property
    def success(self) -> bool:
        return self._success

    @property
    def elapsed_steps(self) -> int:
        return self._steps

    def to_base(self, world: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> the robot base frame."""
        pose = self.base.agent.robot.pose
        p, q = _np(pose.p).reshape(3), _np(pose.q).reshape(4)
        from transforms3d.quaternions import quat2mat

        return (np.asarray(world, np.float64) - p) @ quat2mat(q)

    def to_world(self, base: np.ndarray) -> np.ndarray:
        """(N, 3) robot-base-frame points -> the world frame (the inverse of `to_base`)."""
        pose = self.base.agent.robot.pose
        p, q = _np(pose.p).reshape(3), _np(pose.q).reshape(4)
        from transforms3d.quaternions import quat2mat

        return np.asarray(base, np.float64).reshape(-1, 3) @ quat2mat(q).T + p

    def object_pose(self, model: str) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), wxyz quaternion (4,)) of an object in the world frame."""
        pose = self.base.objs[model].pose
        return _np(pose.p).reshape(3).astype(np.float64), _np(pose.q).reshape(4).astype(np.float64)

    def object_half_extents(self, model: str) -> np.ndarray:
        """(3,) half sizes of the model's bounding box in its own frame (m), from SIMPLER's model info."""
        bbox = self.base.model_db[model]["bbox"]
        scale = float(self.base.episode_model_scales.get(model, 1.0)) if isinstance(self.base.episode_model_scales, dict) else 1.0
        return (np.asarray(bbox["max"]) - np.asarray(bbox["min"])) * scale / 2

    def object_z_range(self, model: str) -> tuple[float, float]:
        """(bottom, top) world heights (m) of the model's bounding box at its current pose."""
        from transforms3d.quaternions import quat2mat

        p, q = self.object_pose(model)
        bbox = self.base.model_db[model]["bbox"]
        lo, hi = np.asarray(bbox["min"]), np.asarray(bbox["max"])
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        z = (corners @ quat2mat(q).T + p)[:, 2]
        return float(z.min()), float(z.max())

    def object_top(self, model: str) -> float:
        """World height of the top of the model's bounding box at its current pose (m)."""
        return self.object_z_range(model)[1]

    @property
    def base_height(self) -> float:
        """World height of the robot base (m): base-frame z = world z - this."""
        return float(_np(self.base.agent.robot.pose.p).reshape(3)[2])

    def world_points(self) -> np.ndarray:
        """(2, 3) world positions of the source object's centre and the receiver's top centre."""
        src, _ = self.object_pose(self.task.source)
        tgt, _ = self.object_pose(self.task.target)
        tgt = np.array([tgt[0], tgt[1], self.object_top(self.task.target)])
        return np.stack([src, tgt])

    def object_positions(self) -> np.ndarray:
        """(6,) float32 positions (m) of the source's centre and the receiver's top centre, in the base frame
        (the frame of the state's xyz); privileged labels recorded next to generated frames."""
        return self.to_base(self.world_points()).reshape(-1).astype(np.float32)

    def image_keypoints(self, positions: np.ndarray | None = None) -> np.ndarray:
        """(4,) float32 image coordinates in [-1, 1] (x right, y down) of the `object_positions` points."""
        world = self.world_points() if positions is None else self.to_world(positions)
        return self.project(world).reshape(-1).astype(np.float32)

    def project(self, world: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 2) float64 image coordinates in [-1, 1] (x right, y down) of the camera."""
        params = self.base.scene.sensors[CAMERA].get_params()
        ext, k = _np(params["extrinsic_cv"])[0], _np(params["intrinsic_cv"])[0]
        world = np.asarray(world, np.float64).reshape(-1, 3)
        cam = np.concatenate([world, np.ones((len(world), 1))], axis=1) @ ext.T  # (N, 3) camera frame
        uv = cam @ k.T
        uv = uv[:, :2] / uv[:, 2:3]
        size = np.array([self.config.camera_width, self.config.camera_height], np.float64)
        return 2 * uv / size - 1

    def label_point(self, model: str) -> np.ndarray:
        """(3,) world point a scene label gives for a model: the centre of an object a gripper could take, the top
        centre of a receiver or fixture (where a placed object rests), as `world_points` gives them."""
        from cover.sim.simpler.tasks import MODELS

        if model == "sink" and "sink" not in self.base.objs:  # the sink is a fixture of the stage, not an object
            p = _np(self.base.sink.pose.p).reshape(3).astype(np.float64)
            return np.array([p[0], p[1], self._sink_top()])
        p, _ = self.object_pose(model)
        if MODELS[model][1] in FIXED_CATEGORIES:
            return np.array([p[0], p[1], self.object_top(model)])
        return p

    def scene_objects(self) -> np.ndarray:
        """(len(MODELS) + 1, 6) float32 privileged scene label, as `TabletopEnv.scene_objects` gives it for the
        embedded suite: one row per `cover.sim.simpler.tasks.MODELS` entry in catalogue order, then the gripper's
        end effector; each row [present (1/0), image x, image y, base-frame x, y, z] (the frame of the state's
        xyz and of `object_positions`). The point is `label_point`. Models not in the scene are all-zero rows. A
        training label (the image tower's targets, the counterfactual chunks' objects), never an observation."""
        from cover.sim.simpler.tasks import MODELS

        names = list(MODELS)
        present = [i for i, m in enumerate(names) if m in self.task.objects
                   or (m == "sink" and self.task.setting == "sink")]
        world = np.stack([self.label_point(names[i]) for i in present] + [self.to_world(self.ee_pose()[0])[0]])
        out = np.zeros((len(names) + 1, 6), np.float32)
        rows = present + [len(names)]
        out[rows, 0] = 1.0
        out[rows, 1:3] = self.project(world)
        out[rows, 3:6] = self.to_base(world)
        return out

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), wxyz quaternion (4,)) of the end effector in the base frame."""
        pose = self.base.agent.controller.controllers["arm"].ee_pose_at_base
        return _np(pose.p).reshape(3).astype(np.float64), _np(pose.q).reshape(4).astype(np.float64)

    def ee_target(self) -> np.ndarray:
        """(3,) the arm controller's target position in the base frame (where the Δ actions accumulate)."""
        target = self.base.agent.controller.controllers["arm"]._target_pose
        return self.ee_pose()[0] if target is None else _np(target.p).reshape(3).astype(np.float64)

    def target_yaw_lead(self) -> float:
        """How far (rad, about the base z axis) the controller's target orientation is turned past the hand's."""
        from transforms3d.euler import quat2euler
        from transforms3d.quaternions import qinverse, qmult

        target = self.base.agent.controller.controllers["arm"]._target_pose
        if target is None:
            return 0.0
        q = qmult(_np(target.q).reshape(4), qinverse(self.ee_pose()[1]))
        return float(quat2euler(q, "sxyz")[2])

    def finger_axis_yaw(self) -> float:
        """Heading (rad, base frame) of the line from the right to the left finger: the direction they close along."""
        agent = self.base.agent
        left = self.to_base(_np(agent.finger1_link.pose.p).reshape(1, 3))[0]
        right = self.to_base(_np(agent.finger2_link.pose.p).reshape(1, 3))[0]
        return math.atan2(left[1] - right[1], left[0] - right[0])

    def yaw_in_base(self, model: str) -> float:
        """Heading (rad, base frame) of the model's own x axis (the long axis of the carrot, spoon, eggplant)."""
        from transforms3d.quaternions import quat2mat

        axis = self.to_base_direction(quat2mat(self.object_pose(model)[1])[:, 0])
        return math.atan2(axis[1], axis[0])

    def to_base_direction(self, v: np.ndarray) -> np.ndarray:
        from transforms3d.quaternions import quat2mat

        return np.asarray(v, np.float64) @ quat2mat(_np(self.base.agent.robot.pose.q).reshape(4))

    def obstacle_top(self, exclude: str = "") -> float:
        """Highest point (base frame z, m) of every object (but `exclude`) and fixture (the sink, in its setting)."""
        tops = [self.object_top(m) for m in self.task.objects if m != exclude]
        if self.task.setting == "sink":
            tops.append(self._sink_top())
        return max(tops) - self.base_height

    def _sink_top(self) -> float:
        """World height of the top of SIMPLER's sink box (11.5 cm above its pose)."""
        return float(_np(self.base.sink.pose.p).reshape(3)[2]) + 0.115

    def gripper_opening(self) -> float:
        q = _np(self.base.agent.robot.get_qpos()).reshape(-1)[-2:].mean()
        return float(np.clip((q - GRIPPER_CLOSED_Q) / (GRIPPER_OPEN_Q - GRIPPER_CLOSED_Q), 0.0, 1.0))

    def is_grasped(self, model: str) -> bool:
        """SIMPLER's contact-based grasp test; right after a `restore`, the snapshot's answer (contacts are stale
        until the next step)."""
        if self._grasped_at_restore is not None:
            return self._grasped_at_restore[model]
        return bool(_np(self.base.agent.is_grasping(self.base.objs[model])).reshape(-1)[0])

    @property
    def movable(self) -> tuple[str, ...]:
        """The scene's objects a gripper could take (the source and distractors that are not receivers or fixtures)."""
        from cover.sim.simpler.tasks import MODELS

        return tuple(m for m in self.task.objects if MODELS[m][1] not in FIXED_CATEGORIES and m in self.base.objs)

    def nearest_movable(self) -> str | None:
        """Of `movable`, the object whose centre is horizontally nearest the end effector, however far (base frame;
        first on a tie; None if the scene has none)."""
        names = self.movable
        if not names:
            return None
        ee = self.ee_pose()[0][:2]
        centres = self.to_base(np.stack([self.object_pose(m)[0] for m in names]))[:, :2]
        return names[int(np.argmin(np.linalg.norm(centres - ee, axis=1)))]

    def grasped_movable(self) -> str | None:
        """The movable object the fingers hold (ManiSkill's contact test; the source first), or None."""
        return next((m for m in self.movable if self.is_grasped(m)), None)

    # ---- internals ----
    def _ms_action(self, action: Any) -> np.ndarray:
        """Our 7-D Bridge action -> the (Δxyz, axis-angle, ±1 gripper) action SIMPLER's controller takes."""
        a = self._validate(action)
        cfg = self.config
        dpos = np.clip(a[0:3], -cfg.max_delta_pos, cfg.max_delta_pos)
        drot = np.clip(a[3:6], -cfg.max_delta_rot, cfg.max_delta_rot)
        gripper = 1.0 if a[6] >= GRIPPER_OPEN_FROM else -1.0
        return np.concatenate([dpos, _rpy_to_axangle(drot), [gripper]]).astype(np.float32)

    def _observation(self, obs: dict[str, Any] | None) -> dict[str, np.ndarray]:
        s = self.config.image_size
        if self.config.render_observations and obs is not None:
            frame = _np(obs["sensor_data"][CAMERA]["rgb"])[0].astype(np.uint8)
            from PIL import Image

            image = np.asarray(Image.fromarray(frame).resize((s, s), Image.BILINEAR))
        else:
            image = np.zeros((s, s, 3), np.uint8)
        self._frame = image
        pos, quat = self.ee_pose()
        state = np.concatenate([pos, ee_rpy(quat), [self.gripper_opening()]]).astype(np.float32)
        return {"image": image, "state": state}

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        return {
            "success": self._success,
            "task": self.task.id,
            "instruction": self.task.instruction,
            "objects": self.task.objects,
            "target": self.task.source,
            # SIMPLER's evaluation runs only after a step: at reset nothing is held
            "grasped": self.grasped_movable() if "is_src_obj_grasped" in info else None,
            "closed_near": self._closed_near,
            "ood": self.task.ood,
            "episode_id": self.episode_id,
        }


def _required(task: SimplerTask) -> tuple[str, ...]:
    from cover.sim.simpler.tasks import required_files

    return required_files(task)


def scene_kwargs(task: SimplerTask, layouts: int = 0, seed: int = 0) -> dict[str, Any]:
    """`CoverBridgeScene-v1` arguments of an OOD task (SIMPLER's grid) or a training scene (`layouts` random ones)."""
    from cover.sim.simpler import scenes

    heights = [sa.TABLE_TOP_Z + _half_height(m) + scenes.OBJECT_DROP for m in task.objects]
    if layouts:
        xyz = scenes.random_configs(heights, layouts, seed)
        rng = np.random.default_rng([seed, 1])
        quats = scenes.yaw_quats(np.concatenate([rng.uniform(-math.pi, math.pi, (layouts, 1)),
                                                 np.zeros((layouts, len(heights) - 1))], axis=1))
    else:
        xyz = scenes.grid_configs(heights)
        quats = scenes.yaw_quats(np.array([[0.0] * len(heights), [math.pi / 2] + [0.0] * (len(heights) - 1)]))
    return dict(
        objects=task.objects, xyz_configs=xyz, quat_configs=quats, instruction=task.instruction,
        model_json=model_json(task.objects), completely_on_target=True,
    )


_HALF_HEIGHTS: dict[str, float] = {}


def _half_height(model: str) -> float:
    """Height of a model's origin above the lowest point of its collision mesh (m), from the laid-out assets."""
    if model not in _HALF_HEIGHTS:
        import trimesh

        root = sa.resolve_root(os.environ.get("MS_ASSET_DIR"))
        mesh = trimesh.load(root / sa.BRIDGE_DIR / "custom" / "models" / model / "collision.obj", force="mesh")
        lo, hi = mesh.bounds
        _HALF_HEIGHTS[model] = float(-lo[2])  # the origin's height above the mesh's lowest point
    return _HALF_HEIGHTS[model]



