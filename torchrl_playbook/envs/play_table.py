"""``PlayTable-v1``: a long-horizon ManiSkill3 table with four sub-tasks, for goal-conditioned play selection.

The agent sees one goal observation in which some sub-tasks are done and has to find which to do, and in what
order (the problem of the paper's Franka Kitchen and CALVIN benchmarks, sec. 6.2). A Panda arm with
``pd_ee_delta_pose`` control, a table and primitive actors only (no asset download):

* ``push_a``: push the red cube A along +x into region 1 (the red disc);
* ``pull_b``: pull the green cube B along -x into region 2 (the green disc);
* ``stack_c``: pick the blue cube C and leave it resting on A;
* ``press_button``: press the yellow button, which lights the lamp above it (the lamp stays lit).

Order matters for one pair: pushing A after C was stacked on it knocks C off (the pusher's fingers reach above
A's top face), so the goal "A in region 1 with C on it" is reached by pushing first
(``benchmarks/play_table_expert.py`` measures how often each order leaves both done).

:meth:`PlayTableEnv.evaluate` returns, per sub-task, whether its condition holds now (``{name}_now``) and whether
it held at some step since reset (``{name}``, latched), and ``success``: every sub-task of the episode's goal
holds now. The goal is ``options={"goal": [names]}`` at reset (default: all four). Initial placements are drawn
from disjoint boxes, so objects never overlap. Runs on ``physx_cpu``, one env per process. The GPU simulator is
refused for now: the button lights the lamp from inside the control step, which on the GPU needs the poses fetched
first, the lamp's pose written for every sub-scene and applied, and that path has not run on a GPU yet.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import sapien
import torch

from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs import Pose

SUBTASKS = ("push_a", "pull_b", "stack_c", "press_button")
#: sub-tasks that must come before others for both to hold at the end: (first, then)
ORDER = (("push_a", "stack_c"),)

HALF = 0.02  # cube half size
REGION_RADIUS = 0.05
SHIFT = 0.15  # a region's centre from its cube's start, along x
BUTTON_RADIUS = 0.025
PRESS_HEIGHT = 0.03  # the TCP below this over the button presses it
LAMP_ON_Z, LAMP_OFF_Z = 0.12, -0.2  # the lamp is a kinematic sphere: raised when lit, under the table when not

# initial placement boxes (x range, y range), disjoint, and every path of the scripted expert clear of the others
BOX_A = ((-0.16, -0.10), (0.10, 0.15))
BOX_B = ((0.02, 0.08), (-0.15, -0.10))
BOX_C = ((-0.04, 0.02), (-0.02, 0.03))
BOX_BUTTON = ((0.08, 0.12), (0.0, 0.04))


def _uniform(box, b: int) -> torch.Tensor:
    lo = torch.tensor([box[0][0], box[1][0]])
    hi = torch.tensor([box[0][1], box[1][1]])
    return lo + torch.rand((b, 2)) * (hi - lo)


@register_env("PlayTable-v1", max_episode_steps=300)
class PlayTableEnv(BaseEnv):
    SUPPORTED_ROBOTS = ["panda"]
    agent: Panda
    subtasks = SUBTASKS

    def __init__(self, *args, robot_uids="panda", robot_init_qpos_noise=0.02, **kwargs):
        backend = str(kwargs.get("sim_backend", "auto"))
        if kwargs.get("num_envs", 1) > 1 or backend.startswith(("physx_cuda", "gpu", "cuda")):
            raise NotImplementedError(f"PlayTable-v1 runs on the CPU simulator only (num_envs=1, sim_backend "
                                      f"'physx_cpu'), got num_envs={kwargs.get('num_envs', 1)}, sim_backend="
                                      f"{backend!r}; for several envs use torchrl.envs.ParallelEnv")
        self.robot_init_qpos_noise = robot_init_qpos_noise
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=[0.3, 0, 0.6], target=[-0.1, 0, 0.1])
        return [CameraConfig("base_camera", pose=pose, width=128, height=128, fov=np.pi / 2, near=0.01, far=100)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.5, 0.6, 0.55], [-0.05, 0.0, 0.05])
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1, near=0.01, far=100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        cube = lambda name, rgb: actors.build_cube(  # noqa: E731
            self.scene, half_size=HALF, color=np.array([*rgb, 255]) / 255, name=name, body_type="dynamic",
            initial_pose=sapien.Pose(p=[0, 0, HALF]))
        self.cube_a = cube("cube_a", (200, 30, 30))
        self.cube_b = cube("cube_b", (30, 160, 40))
        self.cube_c = cube("cube_c", (20, 50, 200))
        disc = lambda name, radius, rgb: actors.build_cylinder(  # noqa: E731
            self.scene, radius=radius, half_length=5e-4, color=np.array([*rgb, 255]) / 255, name=name,
            body_type="kinematic", add_collision=False, initial_pose=sapien.Pose(p=[0, 0, 5e-4]))
        self.region_1 = disc("region_1", REGION_RADIUS, (230, 120, 120))
        self.region_2 = disc("region_2", REGION_RADIUS, (120, 220, 120))
        self.button = disc("button", BUTTON_RADIUS, (240, 200, 20))
        self.lamp = actors.build_sphere(self.scene, radius=0.015, color=np.array([255, 240, 120, 255]) / 255,
                                        name="lamp", body_type="kinematic", add_collision=False,
                                        initial_pose=sapien.Pose(p=[0, 0, LAMP_OFF_Z]))
        self.goal_mask = torch.ones((self.num_envs, len(SUBTASKS)), dtype=torch.bool, device=self.device)
        self.latched = torch.zeros((self.num_envs, len(SUBTASKS)), dtype=torch.bool, device=self.device)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            q = torch.tensor([1.0, 0, 0, 0]).expand(b, 4)
            flat = lambda xy, z: torch.cat([xy, torch.full((b, 1), z)], 1)  # noqa: E731
            a, bb, c, button = (_uniform(box, b) for box in (BOX_A, BOX_B, BOX_C, BOX_BUTTON))
            self.cube_a.set_pose(Pose.create_from_pq(p=flat(a, HALF), q=q))
            self.cube_b.set_pose(Pose.create_from_pq(p=flat(bb, HALF), q=q))
            self.cube_c.set_pose(Pose.create_from_pq(p=flat(c, HALF), q=q))
            shift = torch.tensor([SHIFT, 0.0])
            self.region_1.set_pose(Pose.create_from_pq(p=flat(a + shift, 5e-4), q=q))
            self.region_2.set_pose(Pose.create_from_pq(p=flat(bb - shift, 5e-4), q=q))
            self.button.set_pose(Pose.create_from_pq(p=flat(button, 5e-4), q=q))
            self.lamp.set_pose(Pose.create_from_pq(p=flat(button, LAMP_OFF_Z), q=q))
            goal = (options or {}).get("goal")
            mask = torch.ones(len(SUBTASKS), dtype=torch.bool)
            if goal is not None:
                mask = goal_mask(goal)
            self.goal_mask[env_idx] = mask.to(self.device)
            self.latched[env_idx] = False

    # -- sub-task conditions --------------------------------------------------------------------------------
    @property
    def lamp_lit(self) -> torch.Tensor:
        return self.lamp.pose.p[:, 2] > 0

    def conditions(self) -> torch.Tensor:
        """[num_envs, 4] bool: which sub-tasks hold now, in :data:`SUBTASKS` order."""
        pa, pb, pc = self.cube_a.pose.p, self.cube_b.pose.p, self.cube_c.pose.p
        in_region = lambda p, r: (torch.linalg.norm(p[:, :2] - r.pose.p[:, :2], dim=1) < REGION_RADIUS) & (  # noqa
            p[:, 2] < HALF + 5e-3)
        on_a = (torch.linalg.norm(pc[:, :2] - pa[:, :2], dim=1) < HALF * 2 ** 0.5 + 5e-3) & (
            torch.abs(pc[:, 2] - pa[:, 2] - 2 * HALF) < 5e-3)
        on_a &= ~self.agent.is_grasping(self.cube_c)
        return torch.stack([in_region(pa, self.region_1), in_region(pb, self.region_2), on_a, self.lamp_lit], 1)

    def _after_control_step(self):
        tcp = self.agent.tcp.pose.p
        over = torch.linalg.norm(tcp[:, :2] - self.button.pose.p[:, :2], dim=1) < BUTTON_RADIUS
        pressed = over & (tcp[:, 2] < PRESS_HEIGHT) & ~self.lamp_lit
        if pressed.any():
            idx = torch.nonzero(pressed).flatten()
            p = self.button.pose.p[idx].clone()
            p[:, 2] = LAMP_ON_Z
            self.lamp.set_pose(Pose.create_from_pq(p=p, q=self.lamp.pose.q[idx]))  # batched over idx

    def evaluate(self) -> dict:
        now = self.conditions()
        self.latched |= now
        info = {name: self.latched[:, i] for i, name in enumerate(SUBTASKS)}
        info.update({f"{name}_now": now[:, i] for i, name in enumerate(SUBTASKS)})
        info["success"] = (now | ~self.goal_mask).all(1)
        return info

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        """As ManiSkill's, and the latched flags of the envs whose state is set (all by default) restart from their
        conditions."""
        super().set_state_dict(state, env_idx)
        if env_idx is None:
            self.latched[:] = self.conditions()
        else:
            self.latched[env_idx] = self.conditions()[env_idx]

    def _get_obs_extra(self, info: dict):
        obs = dict(tcp_pose=self.agent.tcp.pose.raw_pose)
        if self.obs_mode_struct.use_state:
            obs.update(cube_a=self.cube_a.pose.raw_pose, cube_b=self.cube_b.pose.raw_pose,
                       cube_c=self.cube_c.pose.raw_pose, region_1=self.region_1.pose.p[:, :2],
                       region_2=self.region_2.pose.p[:, :2], button=self.button.pose.p[:, :2],
                       lamp=self.lamp_lit.float()[:, None])
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return (self.conditions() & self.goal_mask).float().sum(1)

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        # 1 when the goal's sub-tasks all hold, however many the goal names
        return self.compute_dense_reward(obs, action, info) / self.goal_mask.sum(1).clamp_min(1)


def goal_mask(goal) -> torch.Tensor:
    """[4] bool mask of the sub-task names in ``goal``; unknown names raise ``ValueError``."""
    unknown = [g for g in goal if g not in SUBTASKS]
    if unknown:
        raise ValueError(f"unknown PlayTable-v1 sub-tasks {unknown}; known: {', '.join(SUBTASKS)}")
    return torch.tensor([name in goal for name in SUBTASKS])


def step_subtasks(step: str) -> list[str]:
    """The sub-tasks a continual step's play covers, from its comma-separated form (``"push_a,pull_b"``)."""
    return [s.strip() for s in step.split(",") if s.strip()]


def step_file(data_dir: str | Path, step: str) -> Path:
    """Where a continual step's play data lives: ``{data_dir}/PlayTable-v1_{sub-tasks joined by +}.h5``."""
    return Path(data_dir) / f"PlayTable-v1_{'+'.join(step_subtasks(step))}.h5"
