"""Scripted end-effector experts that make multi-modal, mixed-quality demonstrations.

Each expert reads privileged state from the ManiSkill env (object and TCP poses) and emits
``pd_ee_delta_pose`` actions: ``[dx, dy, dz, drx, dry, drz, gripper]`` in [-1, 1] (1 ~ 0.1 m or 0.1 rad of
target motion, ``gripper`` -1 closed, 1 open). Every episode samples

* a **strategy**: a genuinely different path or grasp, so the action distribution in a given state is
  multi-modal (a single Gaussian policy averages the modes);
* a **speed** (gain on the position error) and an **action noise** level, so the data is of mixed quality.

Why scripts rather than motion planning or RL experts: ManiSkill's planners need ``mplib``, which crashes or
needs numpy<2 here, and RL experts cost hours of CPU; a script runs at simulator speed and its strategies are
known and documented. The strategies are listed in :data:`STRATEGIES` and in the README.
"""
from __future__ import annotations

import numpy as np


def _quat_x_axis(q: np.ndarray) -> np.ndarray:
    """World direction of a body's local x axis, from its (w, x, y, z) quaternion."""
    w, x, y, z = q
    return np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])


class ScriptedExpert:
    """Base class: a per-episode plan over phases, followed by a proportional position controller."""

    strategies: tuple[str, ...] = ()

    def __init__(self, env, rng: np.random.Generator, strategy: str | None = None):
        self.env = env  # ManiSkill BaseEnv with num_envs == 1
        self.rng = rng
        if strategy is None:
            strategy = self.strategies[rng.integers(len(self.strategies))]
        if strategy not in self.strategies:
            raise ValueError(f"{type(self).__name__}: unknown strategy {strategy!r}; known: {self.strategies}")
        self.strategy = strategy
        self.speed = float(rng.uniform(0.5, 1.0))
        self.noise = float(rng.uniform(0.0, 0.15))
        self.phase = 0
        self.t = 0

    # -- privileged state ----------------------------------------------------------------------------------
    @property
    def tcp(self) -> np.ndarray:
        return self.env.agent.tcp.pose.p[0].cpu().numpy().astype(np.float64)

    def success(self) -> bool:
        return bool(self.env.evaluate()["success"][0])

    def move(self, target: np.ndarray, gripper: float, gain: float = 25.0) -> np.ndarray:
        action = np.zeros(7)
        action[:3] = np.clip((target - self.tcp) * gain * self.speed, -1.0, 1.0)
        action[6] = gripper
        return action

    def act(self) -> np.ndarray:
        """The next action (float32, shape [7]), with this episode's noise."""
        if self.success():
            action = np.zeros(7)  # hold still: demonstrations then show what to do once the task is done
            action[6] = self.hold_gripper
        else:
            action = self.plan()
            action[:6] += self.rng.normal(0.0, self.noise, 6)
        self.t += 1
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    hold_gripper = -1.0

    def plan(self) -> np.ndarray:
        raise NotImplementedError

    def reached(self, target: np.ndarray, tol: float = 0.012) -> bool:
        return bool(np.linalg.norm(target - self.tcp) < tol)


class _CubeMover(ScriptedExpert):
    """Push (``direction`` +1) or pull (-1) the cube along x: reach the contact side, then sweep to the goal.

    Strategies: ``over`` goes above the contact point and descends; ``left`` / ``right`` descend beside the
    cube and slide around it at table height, so the three paths to the same contact point differ.
    """

    strategies = ("over", "left", "right")
    direction = 1.0
    contact = 0.045  # TCP offset from the cube centre on the contact side
    low = 0.02

    def __init__(self, env, rng, strategy=None):
        super().__init__(env, rng, strategy)
        self.side = float(rng.uniform(0.06, 0.09))
        self.clearance = float(rng.uniform(0.06, 0.1))

    def plan(self) -> np.ndarray:
        cube = self.env.obj.pose.p[0].cpu().numpy()
        goal = self.env.goal_region.pose.p[0].cpu().numpy()
        behind = cube - np.array([self.direction * self.contact, 0.0, 0.0])
        behind[2] = self.low
        if self.strategy == "over":
            waypoints = [behind + [0, 0, self.clearance], behind]
        else:
            y = self.side if self.strategy == "left" else -self.side
            beside = np.array([cube[0], cube[1] + y, self.low])
            waypoints = [beside + [0, 0, self.clearance], beside, np.array([behind[0], cube[1] + y, self.low]), behind]
        if self.phase < len(waypoints):
            target = waypoints[self.phase]
            if self.reached(target):
                self.phase += 1
            return self.move(target, -1.0)
        # sweep: keep the TCP on the cube's contact side, aimed at the goal centre
        aim = goal - np.array([self.direction * (self.contact - 0.02), 0.0, 0.0])
        target = np.array([aim[0], cube[1] + 0.5 * (goal[1] - cube[1]), self.low])
        return self.move(target, -1.0)


class PushCubeExpert(_CubeMover):
    direction = 1.0


class PullCubeExpert(_CubeMover):
    direction = -1.0


class LiftPegUprightExpert(ScriptedExpert):
    """Tip the lying peg upright about one of its ends.

    Strategies: ``far_end`` grasps the end away from the robot and swings it up and back over the near end;
    ``near_end`` grasps the near end and swings it up and forward over the far end. The lower end stays on the
    table as a pivot and the peg turns in a half-closed gripper, then the expert centres the grasp over the
    pivot until the peg stands.
    """

    strategies = ("far_end", "near_end")
    hold_gripper = 0.0

    def __init__(self, env, rng, strategy=None):
        super().__init__(env, rng, strategy)
        self.end = 1.0 if self.strategy == "far_end" else -1.0
        self.offset = float(rng.uniform(0.085, 0.095))
        self.dphi = float(rng.uniform(0.13, 0.17))
        self.speed = float(rng.uniform(0.8, 1.0))
        self.noise = float(rng.uniform(0.0, 0.05))  # the pivot is delicate: less noise than the cube tasks
        self.grip = 0.0
        self.phi = 0.0
        self.pivot = None
        self.k = 0

    def plan(self) -> np.ndarray:
        peg = self.env.peg.pose.p[0].cpu().numpy().astype(np.float64)
        axis = _quat_x_axis(self.env.peg.pose.q[0].cpu().numpy().astype(np.float64))
        grasp = peg + axis * self.end * self.offset
        if self.phase == 0:  # above the grasp point
            target = grasp + [0.0, 0.0, 0.06]
            if np.linalg.norm(target[:2] - self.tcp[:2]) < 0.01:
                self.phase = 1
            return self.move(target, 1.0, gain=25.0)
        if self.phase == 1:  # descend
            target = grasp.copy()
            target[2] = 0.02
            if abs(target[2] - self.tcp[2]) < 0.008:
                self.phase = 2
            return self.move(target, 1.0)
        if self.phase == 2:  # close half-way so the peg can turn in the fingers
            self.k += 1
            if self.k >= 2:
                self.phase = 3
                self.pivot = peg - axis * self.end * 0.12
                self.pivot[2] = 0.0
            return self.move(self.tcp, self.grip)
        if self.phase == 3:  # arc about the pivot
            self.phi = min(np.pi / 2, self.phi + self.dphi)
            d = np.array([self.end, 0.0, 0.0])
            radius = 0.12 + self.offset
            target = self.pivot + radius * np.cos(self.phi) * d + [0.0, 0.0, radius * np.sin(self.phi) + 0.02]
            action = self.move(target, self.grip)
            action[4] = 1.0 if self.phi < np.pi / 2 else 0.0
            if self.phi >= np.pi / 2:
                self.phase = 4
            return action
        # stand it: move the grasp over the bottom end, bottom end onto the table
        up = axis * np.sign(axis[2] if axis[2] != 0 else 1.0)
        bottom = peg - up * 0.12
        top = peg + up * self.offset
        target = self.tcp.copy()
        target[:2] += 2.0 * (bottom[:2] - top[:2])
        target[2] -= bottom[2]
        return self.move(target, self.grip)


class PokeCubeExpert(ScriptedExpert):
    """Grasp the peg near its tail, lift it clear of the table and poke the cube to the goal with its head.

    The peg stays at yaw 0 and pushes along +x: a flat head against the cube turns the cube flush with it, so
    the peg and cube end aligned, as success requires. Strategies: ``straight`` comes in behind the cube on
    its line; ``left`` / ``right`` bring the head in from beside the cube's line (+y or -y) and slide across.
    """

    strategies = ("straight", "left", "right")

    def __init__(self, env, rng, strategy=None):
        super().__init__(env, rng, strategy)
        self.grasp_back = float(rng.uniform(0.06, 0.08))  # grasp point behind the peg's centre
        self.side = float(rng.uniform(0.05, 0.07))
        self.noise = float(rng.uniform(0.0, 0.08))
        self.poke_speed = float(rng.uniform(0.25, 0.4))
        self.k = 0

    def plan(self) -> np.ndarray:
        peg = self.env.peg.pose.p[0].cpu().numpy().astype(np.float64)
        cube = self.env.cube.pose.p[0].cpu().numpy().astype(np.float64)
        goal = self.env.goal_region.pose.p[0].cpu().numpy().astype(np.float64)
        head = self.env.peg_head_pos[0].cpu().numpy().astype(np.float64)
        grasp = peg - np.array([self.grasp_back, 0.0, 0.0])
        if self.phase == 0:
            target = grasp + [0.0, 0.0, 0.06]
            if np.linalg.norm(target[:2] - self.tcp[:2]) < 0.01:
                self.phase = 1
            return self.move(target, 1.0)
        if self.phase == 1:
            target = grasp.copy()
            target[2] = 0.022
            if abs(target[2] - self.tcp[2]) < 0.006:
                self.phase = 2
            return self.move(target, 1.0)
        if self.phase == 2:
            self.k += 1
            if self.k >= 3:
                self.phase = 3
            return self.move(self.tcp, -1.0)
        # move the grasp so that the head follows waypoints; tcp - head is fixed while the peg is held
        offset = self.tcp - head
        behind = np.array([cube[0] - 0.06, cube[1], 0.03])
        if self.phase == 3:
            y = {"straight": 0.0, "left": self.side, "right": -self.side}[self.strategy]
            waypoint = np.array([cube[0] - 0.05 if y else behind[0], cube[1] + y, 0.035])
            if np.linalg.norm(waypoint[:2] - head[:2]) < 0.012:
                self.phase = 4 if y else 5
            return self.move(waypoint + offset, -1.0)
        if self.phase == 4:  # slide across onto the cube's line
            if np.linalg.norm(behind[:2] - head[:2]) < 0.01:
                self.phase = 5
            return self.move(behind + offset, -1.0)
        # poke, slowly (a fast hit spins the cube away): the head to where the cube's face is at the goal
        target = np.array([goal[0] - 0.025, cube[1], 0.03])
        action = self.move(target + offset, -1.0)
        action[:3] = np.clip(action[:3], -self.poke_speed, self.poke_speed)
        return action


class PlayTableExpert(ScriptedExpert):
    """Play on ``PlayTable-v1``: do a random subset of its sub-tasks, 2 to 4, in random order, one after another
    (of ``subtasks`` only, when given: 2 or more of them, or the one).

    Each sub-task is a generator of actions that reads the scene every step: travel at a safe height, then the
    skill (push/pull with the ``over`` or outward-``side`` approach, pick-and-place of C on A, pressing the
    button); a sub-task ends when its condition holds (a pushed cube within 2.5 cm of its region's centre) or
    after ``SUBTASK_STEPS``. ``plan`` forces the order (the scenarios of ``torchrl_playbook.planning`` use it);
    the episode's strategy is the order, e.g. ``push_a>stack_c``. ``finished()`` is True once the plan is done,
    ``completed`` lists the sub-tasks whose condition held when they ended.
    """

    strategies = ("play",)
    SUBTASK_STEPS = 150
    travel_z = 0.14

    def __init__(self, env, rng, strategy=None, plan=None, subtasks=None):
        from torchrl_playbook.envs.play_table import SUBTASKS

        super().__init__(env, rng, "play")
        if plan is None:  # 2 or more of the allowed sub-tasks (of all, by default), or the only one allowed
            pool = list(SUBTASKS if subtasks is None else subtasks)
            plan = [pool[i] for i in rng.permutation(len(pool))[: rng.integers(min(2, len(pool)), len(pool) + 1)]]
            if strategy not in (None, "play"):  # a recorded strategy ("push_a>pull_b") is its plan; drawn
                plan = strategy.split(">")  # above all the same, so the seed's later draws are the recording's
        unknown = [p for p in plan if p not in SUBTASKS]
        if unknown:
            raise ValueError(f"unknown PlayTable-v1 sub-tasks {unknown}; known: {', '.join(SUBTASKS)}")
        self.subtasks = SUBTASKS
        self.todo = list(plan)
        self.strategy = ">".join(plan)
        self.noise = float(rng.uniform(0.0, 0.08))
        self.completed: list[str] = []
        self.sides = {name: str(rng.choice(["over", "side"])) for name in ("push_a", "pull_b")}
        self.sweep_speed = float(rng.uniform(0.25, 0.4))
        self._gen = None
        self._steps = 0

    def finished(self) -> bool:
        return not self.todo and self._gen is None

    def success(self) -> bool:
        return self.finished()

    def holds(self, name: str) -> bool:
        return bool(self.env.conditions()[0, self.subtasks.index(name)])

    def plan(self) -> np.ndarray:
        while True:
            if self._gen is None:
                if not self.todo:
                    return self.move(self.tcp, 1.0)
                self._name = self.todo.pop(0)
                self._gen, self._steps = getattr(self, "_" + self._name)(), 0
            self._steps += 1
            try:
                if self._steps > self.SUBTASK_STEPS:
                    raise StopIteration
                return next(self._gen)
            except StopIteration:
                if self.holds(self._name):
                    self.completed.append(self._name)
                self._gen = None
                if self.finished():
                    return self.move(self.tcp, 1.0)

    # -- skills (generators of actions) ---------------------------------------------------------------------
    def _pos(self, actor) -> np.ndarray:
        return actor.pose.p[0].cpu().numpy().astype(np.float64)

    def _go(self, target_fn, gripper: float, tol: float = 0.012, max_steps: int = 60):
        for _ in range(max_steps):
            target = target_fn()
            if self.reached(target, tol):
                return
            yield self.move(target, gripper)

    def _travel(self, target_fn, gripper: float):
        """Rise to the travel height, cross at it, and stop above ``target_fn()``."""
        if self.tcp[2] < self.travel_z - 0.02:
            up = self.tcp.copy()
            up[2] = self.travel_z
            yield from self._go(lambda: up, gripper, tol=0.02)
        yield from self._go(lambda: np.r_[target_fn()[:2], self.travel_z], gripper, tol=0.015)

    def _mover(self, cube, region, direction: float, side_y: float, name: str):
        contact, low = 0.045, 0.02
        behind = lambda: np.r_[self._pos(cube)[:2] - [direction * contact, 0.0], low]  # noqa: E731
        if self.sides[name] == "over":
            yield from self._travel(behind, -1.0)
            yield from self._go(behind, -1.0)
        else:  # come down beside the cube, on the side away from the other objects, and slide round it
            beside = lambda: np.r_[self._pos(cube)[:2] + [0.0, side_y], low]  # noqa: E731
            yield from self._travel(beside, -1.0)
            yield from self._go(beside, -1.0)
            yield from self._go(lambda: np.r_[behind()[0], self._pos(cube)[1] + side_y, low], -1.0)
            yield from self._go(behind, -1.0)
        for _ in range(80):  # sweep the cube onto its region's centre
            c, g = self._pos(cube), self._pos(region)
            if np.linalg.norm(c[:2] - g[:2]) < 0.025:
                break
            action = self.move(np.r_[g[0] - direction * (contact - 0.02), c[1] + 0.5 * (g[1] - c[1]), low], -1.0)
            action[:3] = np.clip(action[:3], -self.sweep_speed, self.sweep_speed)  # a fast sweep throws the cube
            yield action
        back = self.tcp - [direction * 0.03, 0.0, 0.0]
        yield from self._go(lambda: back, -1.0, max_steps=8)

    def _push_a(self):
        yield from self._mover(self.env.cube_a, self.env.region_1, 1.0, 0.075, "push_a")

    def _pull_b(self):
        yield from self._mover(self.env.cube_b, self.env.region_2, -1.0, -0.075, "pull_b")

    def _stack_c(self):
        c = lambda: self._pos(self.env.cube_c)  # noqa: E731
        yield from self._travel(c, 1.0)
        yield from self._go(lambda: np.r_[c()[:2], 0.02], 1.0, tol=0.008)
        for _ in range(5):
            yield self.move(self.tcp, -1.0)
        up = self.tcp.copy()
        up[2] = self.travel_z
        yield from self._go(lambda: up, -1.0, tol=0.02)
        a = lambda: self._pos(self.env.cube_a)  # noqa: E731
        yield from self._go(lambda: np.r_[a()[:2], self.travel_z], -1.0, tol=0.008, max_steps=80)
        yield from self._go(lambda: np.r_[a()[:2], a()[2] + 0.043], -1.0, tol=0.006)
        for _ in range(4):
            yield self.move(self.tcp, 1.0)
        up = self.tcp.copy()
        up[2] = self.travel_z
        yield from self._go(lambda: up, 1.0, tol=0.02)

    def _press_button(self):
        button = lambda: self._pos(self.env.button)  # noqa: E731
        yield from self._travel(button, -1.0)
        for _ in range(40):
            if self.holds("press_button"):
                break
            yield self.move(np.r_[button()[:2], 0.01], -1.0)
        up = self.tcp.copy()
        up[2] = self.travel_z
        yield from self._go(lambda: up, -1.0, tol=0.02, max_steps=15)


EXPERTS: dict[str, type[ScriptedExpert]] = {
    "PokeCube-v1": PokeCubeExpert,
    "PushCube-v1": PushCubeExpert,
    "PullCube-v1": PullCubeExpert,
    "LiftPegUpright-v1": LiftPegUprightExpert,
    "PlayTable-v1": PlayTableExpert,
}

#: task -> its experts' strategies
STRATEGIES = {task: cls.strategies for task, cls in EXPERTS.items()}
