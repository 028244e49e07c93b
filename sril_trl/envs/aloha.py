"""The bimanual ViperX simulation as a TorchRL environment.

Examples:
    >>> import torch
    >>> from torchrl.envs.utils import check_env_specs
    >>> from sril_trl.envs import make_env
    >>> env = make_env("transfer_cube", seed=0)
    >>> check_env_specs(env, seed=0)
    >>> td = env.reset()
    >>> td["observation", "qpos"].shape, td["observation", "env_state"].shape
    (torch.Size([14]), torch.Size([7]))
    >>> td = env.rand_step(td)
    >>> int(td["next", "stage"])
    0
"""
from __future__ import annotations

import logging
from typing import Sequence

import mujoco
import numpy as np
import torch
from dm_control.rl.control import PhysicsError
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from sril_trl import keys
from sril_trl.envs.control import ServoGains, apply_gains
from sril_trl.envs.robot import (  # noqa: F401  (re-exported: the robot's constants were defined here)
    ARM_JOINTS,
    GRIPPER_CLOSE,
    GRIPPER_OPEN,
    INIT_MOCAP_LEFT,
    INIT_MOCAP_RIGHT,
    START_ARM_POSE,
    gripper_normalize,
    gripper_unnormalize,
)
from sril_trl.envs.scene import compile_physics
from sril_trl.envs.tasks import Task, get_task
from sril_trl.envs.tasks.base import ContactSet, MAX_STAGE

__all__ = ["AlohaEnv", "CONTROLS", "START_ARM_POSE", "gripper_normalize", "gripper_unnormalize"]

logger = logging.getLogger(__name__)

CONTROLS = ("joint", "joint_velocity", "ee")
#: bound of the target velocities of ``control="joint_velocity"`` in the action spec (rad/s; gripper: 1/s)
VELOCITY_LIMIT = 10.0
SUBSTEPS = 10  # physics steps of 0.002 s per control step of DT = 0.02 s


class AlohaEnv(EnvBase):
    """A bimanual ViperX 300 task (ACT/ALOHA sim) with staged reward, as an unbatched TorchRL env.

    Args:
        task: a task id of :data:`sril_trl.envs.TASKS` or a :class:`~sril_trl.envs.tasks.Task`.

    Keyword Args:
        obs: ``"state"`` (qpos, qvel, eeft, env_state, last_action) or ``"pixels"`` (the same plus
            ``("observation", "image", cam)`` uint8 [3, H, W] per camera).
        cameras: cameras rendered in pixel mode (scene cameras: top, angle, left_pillar, right_pillar,
            front_close, left_wrist, right_wrist).
        image_size: (H, W) of every image.
        control: ``"joint"`` (action [14]: per arm 6 joint targets + normalized gripper), ``"joint_velocity"``
            (action [28]: the 14 position targets then their 14 target velocities, fed forward:
            ``force = kp (q* - q) + kv (qd* - qd)``, needs gains with ``damping > 0``) or ``"ee"``
            (action [16]: per arm mocap xyz, quat and normalized gripper; the scripted experts' mode).
        gains: the servos, ``"stock"`` (the scene's), ``"high"`` or a mapping of scales; see
            :class:`~sril_trl.envs.control.ServoGains`.
        seed: seeds the object-pose randomization.
        max_steps: episode length in control steps (default: the task's).
        terminate_on_success: end the episode when stage 4 is reached (else run to the time limit).
        strict_success: tasks that support it use their stricter success rule (transfer_cube: the
            right gripper must have let go).
        published_stages: use the tasks' stage rules alone, as published (ACT's contact rules for the
            two ACT tasks). Default (False): a stage counts only once every object has rested on its
            support since the reset (:meth:`~sril_trl.envs.tasks.Task.episode_stage`; the objects spawn
            a little over the table and land within a few steps), so a finger on a cube still falling
            from its spawn height is no transfer. In normal episodes both give the same stages.

    Input ``"skip_render"`` (bool [1], optional): the caller will not read this step's images; the env
    does not render and repeats the last frame. Output ``"rendered"`` says whether it rendered.
    A MuJoCo ``PhysicsError`` ends the episode as a failure with ``"fault"`` set.
    """

    batch_locked = True

    def __init__(
        self,
        task: str | Task,
        *,
        obs: str = "state",
        cameras: Sequence[str] = ("top",),
        image_size: tuple[int, int] = (480, 640),
        control: str = "joint",
        seed: int | None = None,
        max_steps: int | None = None,
        terminate_on_success: bool = True,
        strict_success: bool = False,
        gains: str | dict | ServoGains = "stock",
        published_stages: bool = False,
    ):
        super().__init__(batch_size=torch.Size([]))
        self.task = get_task(task) if isinstance(task, str) else task
        if obs not in ("state", "pixels"):
            raise ValueError(f"obs must be 'state' or 'pixels', got {obs!r}")
        if control not in CONTROLS:
            raise ValueError(f"control must be one of {list(CONTROLS)}, got {control!r}")
        self.gains = ServoGains.resolve(gains)
        if control == "joint_velocity" and self.gains.damping <= 0:
            raise ValueError(
                "control='joint_velocity' feeds target velocities forward through kv = damping x kp and "
                f"needs gains with damping > 0, got {self.gains}"
            )
        image_size = tuple(int(s) for s in image_size)
        if len(image_size) != 2 or min(image_size) < 1:
            raise ValueError(f"image_size must be (H, W) with positive sizes, got {image_size}")
        self.obs_mode = obs
        self.cameras = tuple(cameras) if obs == "pixels" else ()
        if obs == "pixels" and not self.cameras:
            raise ValueError("pixel observations need at least one camera")
        self.image_size = image_size
        self.control = control
        self.max_steps = int(max_steps or self.task.max_steps)
        self.terminate_on_success = terminate_on_success
        self.strict_success = strict_success
        self.published_stages = bool(published_stages)

        self.physics = compile_physics(self.task.build_spec("ee" if control == "ee" else "joint"))
        model = self.physics.model
        known = [model.id2name(i, "camera") for i in range(model.ncam)]
        for cam in self.cameras:
            if cam not in known:
                raise ValueError(f"unknown camera {cam!r} for task {self.task.name}; cameras: {known}")
        self._bound = self.task.bind(self.physics)
        self._finger_actuators = self._finger_actuator_ids()
        apply_gains(self.physics.model, self.gains, self._finger_actuators)
        self._renderer: mujoco.Renderer | None = None
        self._frames: dict[str, torch.Tensor] = {}
        self._step_count = 0
        self._last_action = np.zeros(keys.ACTION_DIM)
        self._rng = np.random.default_rng(seed)
        self._make_specs()

    # -- specs ---------------------------------------------------------------------------------
    def _finger_actuator_ids(self) -> np.ndarray:
        model = self.physics.model
        ids = []
        for side in ("left", "right"):
            for finger in ("left_finger", "right_finger"):
                joint = model.name2id(f"vx300s_{side}/{finger}", "joint")
                ids.append(int(np.flatnonzero(model.actuator_trnid[:, 0] == joint)[0]))
        return np.asarray(ids)

    def _make_specs(self) -> None:
        f32 = torch.float32
        obs = {
            "qpos": Unbounded(shape=(14,), dtype=f32),
            "qvel": Unbounded(shape=(14,), dtype=f32),
            "eeft": Unbounded(shape=(2,), dtype=f32),
            "env_state": Unbounded(shape=(self.task.env_state_dim,), dtype=f32),
            "last_action": Unbounded(shape=(keys.ACTION_DIM,), dtype=f32),
        }
        if self.cameras:
            h, w = self.image_size
            obs["image"] = Composite(
                {
                    cam: Bounded(0, 255, shape=(3, h, w), dtype=torch.uint8)
                    for cam in self.cameras
                }
            )
        self.observation_spec = Composite(
            observation=Composite(obs),
            stage=Bounded(0, MAX_STAGE, shape=(1,), dtype=torch.int64),
            success=Binary(n=1, dtype=torch.bool),
            rendered=Binary(n=1, dtype=torch.bool),
            fault=Binary(n=1, dtype=torch.bool),
        )
        self.state_spec = Composite(skip_render=Binary(n=1, dtype=torch.bool))
        self.reward_spec = Unbounded(shape=(1,), dtype=f32)
        self.done_spec = Composite(
            {k: Binary(n=1, dtype=torch.bool) for k in ("done", "terminated", "truncated")}
        )
        if self.control != "ee":
            ctrl_range = self.physics.model.actuator_ctrlrange
            arm = [i for i in range(16) if i not in self._finger_actuators]
            low = np.zeros(14)
            high = np.ones(14)
            for arm_i, side in enumerate((0, 7)):
                rows = arm[arm_i * ARM_JOINTS : (arm_i + 1) * ARM_JOINTS]
                low[side : side + ARM_JOINTS] = ctrl_range[rows, 0]
                high[side : side + ARM_JOINTS] = ctrl_range[rows, 1]
            if self.control == "joint_velocity":
                vmax = np.full(14, VELOCITY_LIMIT)
                low, high = np.concatenate([low, -vmax]), np.concatenate([high, vmax])
            self.action_spec = Bounded(
                torch.as_tensor(low, dtype=f32), torch.as_tensor(high, dtype=f32), shape=low.shape, dtype=f32
            )
        else:
            low = torch.tensor([-1, -1, -1, -1, -1, -1, -1, 0] * 2, dtype=f32)
            self.action_spec = Bounded(low, torch.ones(16, dtype=f32) + (low == 0), shape=(16,), dtype=f32)

    # -- seeding ---------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None):
        self._rng = np.random.default_rng(seed)

    # -- physics <-> observations ----------------------------------------------------------------
    def _robot_state(self) -> tuple[np.ndarray, np.ndarray]:
        data = self.physics.data
        qpos = np.empty(14)
        qvel = np.empty(14)
        for out, raw in ((qpos, data.qpos), (qvel, data.qvel)):
            out[0:6] = raw[0:6]
            out[7:13] = raw[8:14]
        qpos[6] = gripper_normalize(data.qpos[6])
        qpos[13] = gripper_normalize(data.qpos[14])
        scale = GRIPPER_OPEN - GRIPPER_CLOSE
        qvel[6] = data.qvel[6] / scale
        qvel[13] = data.qvel[14] / scale
        return qpos, qvel

    def _eeft(self) -> np.ndarray:
        force = np.abs(self.physics.data.actuator_force[self._finger_actuators])
        return np.array([force[0] + force[1], force[2] + force[3]]) / 2

    def _render(self) -> None:
        if self._renderer is None:
            h, w = self.image_size
            self._renderer = mujoco.Renderer(self.physics.model.ptr, h, w)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        for cam in self.cameras:
            self._renderer.update_scene(self.physics.data.ptr, cam)
            self._frames[cam] = torch.from_numpy(self._renderer.render().transpose(2, 0, 1).copy())

    def _observation(self, render: bool, stage: int, fault: bool = False) -> TensorDict:
        qpos, qvel = self._robot_state()
        state = np.concatenate(
            [
                qpos,
                qvel,
                self._eeft(),
                self.task.read_env_state(self._bound, self.physics),
                self._last_action,
            ]
        )
        state = torch.as_tensor(state, dtype=torch.float32)
        qpos_t, qvel_t, eeft_t, env_state_t, last_t = state.split(
            [14, 14, 2, self.task.env_state_dim, 14]
        )
        obs = {"qpos": qpos_t, "qvel": qvel_t, "eeft": eeft_t, "env_state": env_state_t, "last_action": last_t}
        rendered = False
        if self.cameras:
            if render or not self._frames:
                self._render()
                rendered = True
            obs["image"] = dict(self._frames)
        # one tensor for the per-step flags (a torch.tensor call per flag is a measurable cost)
        flags = torch.tensor([stage >= MAX_STAGE, rendered, fault, False])
        return TensorDict(
            {
                "observation": obs,
                "stage": torch.full((1,), stage, dtype=torch.int64),
                "success": flags[0:1],
                "rendered": flags[1:2],
                "fault": flags[2:3],
                "skip_render": flags[3:4],
            },
            batch_size=[],
        )

    def _stage(self) -> int:
        contacts = ContactSet(self.physics)
        kwargs = {"strict": True} if self.strict_success and self.task.name == "transfer_cube" else {}
        return self.task.episode_stage(
            self._bound, contacts, self.physics, published=self.published_stages, **kwargs
        )

    # -- reset / step ----------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        poses = None
        if tensordict is not None and "object_poses" in tensordict.keys():
            poses = tensordict["object_poses"].detach().cpu().numpy().astype(np.float64).reshape(-1)
            if poses.shape != (self.task.env_state_dim,):
                raise ValueError(
                    f"'object_poses' must have shape [{self.task.env_state_dim}] for task "
                    f"{self.task.name}, got {list(poses.shape)}"
                )
        if poses is None:
            poses = self.task.sample_object_poses(self._rng)
        self.physics.reset()
        with self.physics.reset_context():
            data = self.physics.data
            data.qpos[:16] = START_ARM_POSE
            self.task.write_env_state(self._bound, self.physics, poses)
            if self.control != "ee":
                data.ctrl[:] = START_ARM_POSE
            else:
                data.mocap_pos[0], data.mocap_quat[0] = INIT_MOCAP_LEFT[:3], INIT_MOCAP_LEFT[3:]
                data.mocap_pos[1], data.mocap_quat[1] = INIT_MOCAP_RIGHT[:3], INIT_MOCAP_RIGHT[3:]
                data.ctrl[:] = [GRIPPER_CLOSE, -GRIPPER_CLOSE] * 2
        self._step_count = 0
        self._bound.start_episode(self.physics)  # the rest guard's per-episode state (Task.episode_stage)
        qpos, _ = self._robot_state()
        self._last_action = qpos.copy()
        self._frames = {}
        out = self._observation(render=True, stage=self._stage())
        return out.update(self.full_done_spec.zero())

    def _apply_action(self, action: np.ndarray) -> None:
        data = self.physics.data
        if self.control == "joint_velocity":
            # ctrl = q* + (kv / kp) qd*: with bias -kp q - kv qd the force is kp (q* - q) + kv (qd* - qd)
            action = action[:14] + self.gains.damping * action[14:]
        if self.control != "ee":
            if self.gains.boosted:
                action = self.gains.boost_command(action[:14], self._robot_state()[0])
            left, right = action[:7], action[7:]
            gl, gr = gripper_unnormalize(left[6]), gripper_unnormalize(right[6])
            data.ctrl[:] = np.concatenate([left[:6], [gl, -gl], right[:6], [gr, -gr]])
        else:
            left, right = action[:8], action[8:]
            data.mocap_pos[0], data.mocap_quat[0] = left[:3], left[3:7]
            data.mocap_pos[1], data.mocap_quat[1] = right[:3], right[3:7]
            gl, gr = gripper_unnormalize(left[7]), gripper_unnormalize(right[7])
            data.ctrl[:] = [gl, -gl, gr, -gr]

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        expected = self.action_spec.shape
        if action.shape != expected:
            raise ValueError(f"'action' must have shape {list(expected)}, got {list(action.shape)}")
        if not action.is_floating_point():
            raise TypeError(f"'action' must be a floating-point tensor (float32), got {action.dtype}")
        if action.dtype != torch.float32:
            action = action.to(torch.float32)  # the spec's dtype: a float64 beyond its range becomes inf here
        if not bool(torch.isfinite(action).all()):
            raise ValueError(
                f"'action' has non-finite values (or values beyond the float32 range): {action.tolist()}"
            )
        action = action.detach().cpu().numpy().astype(np.float64)
        skip = tensordict.get(keys.SKIP_RENDER, None)
        render = not (skip is not None and bool(skip.any()))
        self._apply_action(action)
        fault = False
        try:
            self.physics.step(SUBSTEPS)
        except PhysicsError as err:
            logger.warning("physics fault in %s at step %d: %s", self.task.name, self._step_count, err)
            fault = True
        self._step_count += 1
        if self.control != "ee":
            self._last_action = action[:14]
        stage = 0 if fault else self._stage()
        out = self._observation(render=render, stage=stage, fault=fault)
        success = stage >= MAX_STAGE
        terminated = fault or (success and self.terminate_on_success)
        truncated = (not terminated) and self._step_count >= self.max_steps
        done = torch.tensor([terminated, truncated, terminated or truncated])
        out["reward"] = torch.full((1,), float(stage))
        out["terminated"] = done[0:1]
        out["truncated"] = done[1:2]
        out["done"] = done[2:3]
        return out

    # -- helpers for experts and tests -------------------------------------------------------------
    def mocap_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Current (left, right) mocap poses [7] (xyz, quat) of the end-effector scene."""
        data = self.physics.data
        return (
            np.concatenate([data.mocap_pos[0], data.mocap_quat[0]]),
            np.concatenate([data.mocap_pos[1], data.mocap_quat[1]]),
        )

    def gripper_ctrl(self) -> np.ndarray:
        """Normalized (left, right) gripper commands currently applied."""
        ctrl = self.physics.data.ctrl[self._finger_actuators]
        return gripper_normalize(ctrl[[0, 2]])

    def close(self, *, raise_if_closed: bool = True):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)
