"""Scripted Fetch experts: phase machines over the ground-truth state with a proportional controller.

An expert reads the raw gymnasium-robotics observation dict (``observation``, ``achieved_goal``,
``desired_goal``) and returns a ``(4,)`` float32 action in ``[-1, 1]``: a Cartesian gripper displacement
(1.0 = 5 cm per step) and a gripper command (+1 open, -1 close). The wrapped pixel env keeps this dict in
``FetchPixelObservation.last_raw_observation``. On the multi-object tasks the experts take the instructed block
and destination from the env's ground truth (``achieved_goal`` / ``desired_goal``), never from the text.
"""

from collections.abc import Iterable

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from lerobot_mantis.envs.fetch import use_headless_gl

GAIN = 10.0  # action per metre of position error: saturates (5 cm/step) beyond 10 cm
BLOCK_HALF_SIZE = 0.025
OPEN, CLOSED = 1.0, -1.0


def _action(position_error: np.ndarray, gripper: float = 0.0) -> np.ndarray:
    """Proportional displacement towards `position_error`, clipped to the action range, plus a gripper command."""
    action = np.empty(4, dtype=np.float32)
    action[:3] = np.clip(GAIN * position_error, -1.0, 1.0)
    action[3] = gripper
    return action


def _split(raw_observation: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gripper position, object position and goal from a Push/PickAndPlace observation dict."""
    state = raw_observation["observation"]
    return state[0:3], state[3:6], raw_observation["desired_goal"]


def _split_instructed(raw_observation: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gripper position, instructed block and instructed destination from a multi-object observation dict."""
    return (
        raw_observation["observation"][0:3],
        raw_observation["achieved_goal"],
        raw_observation["desired_goal"],
    )


class ReachExpert:
    """Moves the gripper straight to the goal."""

    def reset(self) -> None:
        """Nothing to reset: the controller is memoryless."""

    def __call__(self, raw_observation: dict) -> np.ndarray:
        grip = raw_observation["observation"][0:3]
        return _action(raw_observation["desired_goal"] - grip)


class InstructedReachExpert(ReachExpert):
    """ReachExpert for FetchReachMulti: moves in a straight line to the instructed target (the env's ground truth),
    which the layout keeps clear of the other targets (a per-axis clipped step would bend the path)."""

    def __call__(self, raw_observation: dict) -> np.ndarray:
        error = raw_observation["desired_goal"] - raw_observation["observation"][0:3]
        return _action(error / max(1.0, GAIN * np.abs(error).max()))  # the largest step component at most 1


class PushExpert:
    """Rises, moves behind the block (opposite the goal), descends and pushes the block onto the goal.

    The gripper is blocked closed in FetchPush, so its fingertips act as a pusher. The push target is
    recomputed from the block every step, which steers the block back onto the line to the goal; if the
    fingers slip beside the block, the expert lifts and lines up again.
    """

    approach_height = 0.08  # above the block centre while moving behind it: clears the block top
    standoff = BLOCK_HALF_SIZE + 0.03  # gripper-to-block-centre distance when lined up behind the block
    push_depth = 0.08  # push target this far past the lined-up point: a steady push that slows near the goal
    goal_tolerance = 0.01  # stop pushing once the block is this close to the goal
    split = staticmethod(_split)

    def reset(self) -> None:
        """Start a new episode in the approach phase."""
        self.phase = "approach"

    def __call__(self, raw_observation: dict) -> np.ndarray:
        grip, block, goal = self.split(raw_observation)
        to_goal = goal[:2] - block[:2]
        distance_to_goal = np.linalg.norm(to_goal)
        direction = to_goal / max(distance_to_goal, 1e-6)
        behind = block.copy()
        behind[:2] -= self.standoff * direction
        offset = grip[:2] - block[:2]
        lateral_error = abs(offset[0] * direction[1] - offset[1] * direction[0])
        beside_block = offset @ direction > -BLOCK_HALF_SIZE

        if self.phase == "push" and (lateral_error > 2 * BLOCK_HALF_SIZE or beside_block):
            self.phase = "approach"
        if self.phase == "approach":
            target = behind + [0.0, 0.0, self.approach_height]
            if grip[2] < target[2] - 0.02:
                # Rise before moving sideways so the fingers do not sweep through the block.
                target[:2] = grip[:2]
            elif np.linalg.norm(target[:2] - grip[:2]) < 0.01:
                self.phase = "descend"
        if self.phase == "descend":
            target = behind
            if abs(grip[2] - block[2]) < 0.01:
                self.phase = "push"
        if self.phase == "push":
            if distance_to_goal < self.goal_tolerance:
                return _action(np.zeros(3))
            target = behind.copy()
            target[:2] += min(distance_to_goal, self.push_depth) * direction
        return _action(target - grip)


class PickAndPlaceExpert:
    """The classic baselines Fetch demo controller: approach above, descend open, grasp, carry to the goal.

    With a ``carry_height`` it lifts the block that high above the goal before moving sideways and lowers it
    onto the goal from above, so that it passes over other blocks instead of dragging through them.
    """

    approach_height = 0.03
    grasp_steps = 3  # steps with the gripper closing before lifting
    hold_distance = 0.02  # block further than this from the gripper while carrying counts as dropped
    carry_height: float | None = None
    over_goal = 0.02  # lateral distance from the goal under which the block is lowered
    split = staticmethod(_split)

    def reset(self) -> None:
        """Start a new episode in the approach phase."""
        self.phase = "approach"
        self.grasp_countdown = self.grasp_steps

    def __call__(self, raw_observation: dict) -> np.ndarray:
        grip, block, goal = self.split(raw_observation)
        if self.phase == "carry" and np.linalg.norm(block - grip) > self.hold_distance:
            self.reset()
        if self.phase == "approach":
            target = block + [0.0, 0.0, self.approach_height]
            if np.linalg.norm(target - grip) < 0.01:
                self.phase = "descend"
            return _action(target - grip, OPEN)
        if self.phase == "descend":
            if np.linalg.norm(block - grip) < 0.01:
                self.phase = "grasp"
            return _action(block - grip, OPEN)
        if self.phase == "grasp":
            self.grasp_countdown -= 1
            if self.grasp_countdown <= 0:
                self.phase = "carry"
            return _action(block - grip, CLOSED)
        return _action(self._carry_target(block, goal) - block, CLOSED)

    def _carry_target(self, block: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where to move the grasped block next: the goal, or via the carry height when set."""
        if self.carry_height is None or np.linalg.norm(goal[:2] - block[:2]) < self.over_goal:
            return goal
        cruise = goal[2] + self.carry_height
        if block[2] < cruise - 0.02:
            return np.array([block[0], block[1], cruise])  # straight up first
        return np.array([goal[0], goal[1], cruise])


class InstructedPushExpert(PushExpert):
    """PushExpert for FetchPushMulti: pushes the instructed block (the env's ground truth) onto the target."""

    split = staticmethod(_split_instructed)


class InstructedPickAndPlaceExpert(PickAndPlaceExpert):
    """PickAndPlaceExpert for FetchPickPlaceZones: carries the instructed block over the others to its zone."""

    carry_height = 0.1  # the carried block's bottom clears the other blocks' tops by 5 cm
    split = staticmethod(_split_instructed)


EXPERTS = {
    "FetchReach-v4": ReachExpert,
    "FetchPush-v4": PushExpert,
    "FetchPickAndPlace-v4": PickAndPlaceExpert,
    "FetchPushMulti-v0": InstructedPushExpert,
    "FetchPickPlaceZones-v0": InstructedPickAndPlaceExpert,
    "FetchReachMulti-v0": InstructedReachExpert,
}


def make_expert(task: str) -> ReachExpert | PushExpert | PickAndPlaceExpert:
    """Return a fresh expert for `task` (a gymnasium-robotics Fetch id), already reset."""
    if task not in EXPERTS:
        raise ValueError(f"No scripted expert for {task!r}; experts exist for {sorted(EXPERTS)}.")
    expert = EXPERTS[task]()
    expert.reset()
    return expert


def expert_success_rate(
    task: str, seeds: Iterable[int], episode_length: int = 50, progress: bool = False
) -> float:
    """Fraction of `seeds` whose episode ends with the goal reached, on a state-only (unrendered) env."""
    use_headless_gl()  # mujoco picks its renderer when first imported, and a pixel env may follow in this process
    import gymnasium_robotics  # noqa: F401  (registers the Fetch ids)

    expert = make_expert(task)
    env = gym.make(task, max_episode_steps=episode_length, disable_env_checker=True)
    successes = 0
    seeds = list(seeds)
    for seed in tqdm(seeds, desc=f"{task} expert", disable=not progress):
        raw_observation, _ = env.reset(seed=seed)
        expert.reset()
        truncated = terminated = False
        while not (terminated or truncated):
            raw_observation, _, terminated, truncated, info = env.step(expert(raw_observation))
        successes += bool(info["is_success"])
    env.close()
    return successes / len(seeds)
