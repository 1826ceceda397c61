"""Language-conditioned multi-object Fetch tasks: the instruction decides which block goes where.

Built on gymnasium-robotics' Fetch push and pick-and-place models and their `MujocoFetchEnv` (robot, table,
`_set_action`, mocap control, observation helpers), edited with `mujoco.MjSpec`: three coloured blocks instead of
the black one, and flat destination markers on the table (a push target, or two zones) instead of the floating
goal sphere, which would give the instructed destination away.

Every reset lays out blocks and destinations at random (from the reset seed), picks the instructed
(object, destination) pair and words it with a random instruction of the configured set that is true of this
scene (`lerobot_mantis.envs.instructions.MULTI_OBJECT_INSTRUCTIONS`). The raw observation gives the instructed
block's position as ``achieved_goal`` and its destination as ``desired_goal`` (for scripted experts), while its
``observation`` vector lists every block and destination in a fixed order, so it does not reveal the instruction.
`resolve` maps any instruction of the task to the pair it denotes in the simulated scene.

``info["is_success"]`` is the instructed block within 5 cm of the instructed destination while no other block has
been moved; ``info["wrong_object"]`` latches once another block is displaced by more than 3 cm (pushed, lifted or
put into a zone), and ``info["wrong_destination"]`` flags the instructed block at a non-instructed destination.
The reward is Fetch's own (the instructed block's distance to the instructed destination).
"""

import os
from dataclasses import dataclass

import mujoco
import numpy as np
from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv
from gymnasium_robotics.utils import rotations

from lerobot_mantis.envs.fetch import FRONT_CAMERA_CONFIG, camera_axes, check_action, image_x
from lerobot_mantis.envs.instructions import (
    MULTI_OBJECT_INSTRUCTIONS,
    OBJECT_COLOURS,
    Referent,
    check_instruction_set,
)

COLOUR_RGBA = {"red": (0.85, 0.1, 0.1, 1.0), "blue": (0.1, 0.3, 0.9, 1.0), "yellow": (0.95, 0.8, 0.1, 1.0)}
MARKER_RGBA = (0.12, 0.12, 0.12, 1.0)  # push target and zones: dark on the light table
TABLE_TOP = 0.4  # z of gymnasium-robotics' table surface
MARKER_HALF_THICKNESS = 0.0005
ROBOT_QPOS = {"robot0:slide0": 0.405, "robot0:slide1": 0.48, "robot0:slide2": 0.0}  # as in Fetch's own tasks
ROBOT_BASE = "robot0:base_link"
OBJECT_SPACING = 0.1  # between block centres at reset: room for the fingers around the instructed block
# Horizontal separation of block centres in the front image (tangent units; 0.08 is about 12 px at 128 px), so
# that "the second block from the left" is plain to see.
IMAGE_SPACING = 0.08
WRONG_OBJECT_DISPLACEMENT = 0.03
VIEW_TOLERANCE = 0.005  # a ray to a visible point first hits a surface at most this much before the point
# Points checked for visibility across a block's top face or a marker, in units of its half size.
VIEW_GRID = 0.7 * np.array([[x, y, 0.0] for x in (-1, 0, 1) for y in (-1, 0, 1)])
# FetchPushMulti-v0 needs 1 037 draws on average (300 seeds; the arm hides many blocks from the front camera), and
# some seeds more than 10 000 (1095352899: 11 582). A draw costs about 0.1 ms. Layouts that a lower limit found
# stay the same, since the draws come in the same order.
LAYOUT_TRIES = 100_000


@dataclass(frozen=True)
class Instruction:
    """An instruction and its ground truth: the names of the block to move and of its destination."""

    text: str
    object: str
    destination: str


# agent_pos layout (see _get_obs): gripper (10 values), 15 per block, then 3 per destination.
STATE_GRIPPER_SIZE, STATE_BLOCK_SIZE = 10, 15


def block_positions(agent_pos: np.ndarray) -> np.ndarray:
    """(..., n_blocks, 3) block positions read from a multi-object task's (..., state) agent_pos."""
    n_blocks = len(OBJECT_COLOURS)
    blocks = agent_pos[..., STATE_GRIPPER_SIZE : STATE_GRIPPER_SIZE + n_blocks * STATE_BLOCK_SIZE]
    return blocks.reshape(*agent_pos.shape[:-1], n_blocks, STATE_BLOCK_SIZE)[..., :3]


def destination_positions(agent_pos: np.ndarray) -> np.ndarray:
    """(..., n_destinations, 3) destination positions read from a multi-object task's agent_pos."""
    start = STATE_GRIPPER_SIZE + len(OBJECT_COLOURS) * STATE_BLOCK_SIZE
    destinations = agent_pos[..., start:]
    return destinations.reshape(*agent_pos.shape[:-1], destinations.shape[-1] // 3, 3)


def _ranks(values: np.ndarray) -> np.ndarray:
    """1-based rank of each value, smallest first."""
    return np.argsort(np.argsort(values)) + 1


def _denoted(referent: Referent, facts: list[dict]) -> list[int]:
    """Indices of the items whose facts fit `referent`."""
    return [index for index, item in enumerate(facts) if referent.holds(item, len(facts))]


def _segment_distance(points: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Distance of each 2-D point to the segment from `start` to `end`."""
    along = end - start
    t = np.clip((points - start) @ along / max(along @ along, 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (start + t[:, None] * along), axis=1)


def _instruction_meanings(task: str) -> dict[str, tuple[Referent, Referent]]:
    """Every instruction text of `task` (all sets) mapped to its (object, destination) referents."""
    meanings = {}
    for name, instructions in MULTI_OBJECT_INSTRUCTIONS[task].items():
        for text, object_ref, destination_ref in instructions.texts():
            if meanings.get(text, (object_ref, destination_ref)) != (object_ref, destination_ref):
                raise ValueError(f"{task}: {text!r} ({name} set) has two meanings in the instruction table.")
            meanings[text] = (object_ref, destination_ref)
    return meanings


class MultiObjectFetchEnv(MujocoFetchEnv):
    """Three coloured blocks, destination markers and an instruction naming one block and one destination.

    Subclasses choose the Fetch model, the destinations (``destination_names``, marker geometry) and how a
    layout is drawn (`_propose_layout`, `_layout_ok`).
    """

    task: str  # the id it is registered under, a key of MULTI_OBJECT_INSTRUCTIONS
    destination_names: tuple[str, ...]
    marker_type: mujoco.mjtGeom
    marker_size: tuple[float, float, float]
    destination_clearance: float  # block to destination centre distance at reset
    gripper_clearance: float  # block to initial gripper distance (xy) at reset

    def __init__(
        self,
        model_path: str,
        block_gripper: bool,
        gripper_extra_height: float,
        instruction_set: str = "id",
        default_camera_config: dict = FRONT_CAMERA_CONFIG,
        reward_type: str = "sparse",
        **kwargs,
    ):
        check_instruction_set(instruction_set, self.task)
        self.instruction_set = instruction_set
        # "Left", "right" and image ranks are as this camera sees them; layouts keep the blocks apart in its image.
        self.front_camera = default_camera_config
        self.object_names = tuple(f"object{index}" for index in range(len(OBJECT_COLOURS)))
        self.instruction: Instruction | None = None  # drawn by every reset
        self._meanings = _instruction_meanings(self.task)
        self._instructed = (0, 0)  # (object, destination) indices
        self._planned_facts: tuple[list[dict], list[dict]] = ([], [])
        self._start_positions = np.zeros((len(self.object_names), 3))
        self._wrong_object = False
        # Spread along the back of the table while the arm moves into its start pose; every reset moves them.
        parked = {
            f"{name}:joint": [1.15, 0.53 + 0.22 * index, TABLE_TOP, 1.0, 0.0, 0.0, 0.0]
            for index, name in enumerate(self.object_names)
        }
        super().__init__(
            model_path=model_path,
            has_object=True,
            block_gripper=block_gripper,
            n_substeps=20,
            gripper_extra_height=gripper_extra_height,
            target_in_the_air=False,
            target_offset=0.0,
            obj_range=0.15,
            target_range=0.15,
            distance_threshold=0.05,
            initial_qpos={**ROBOT_QPOS, **parked},
            reward_type=reward_type,
            default_camera_config=default_camera_config,
            **kwargs,
        )

    # Model -------------------------------------------------------------------------------------------------------

    def _initialize_simulation(self):
        """MujocoRobotEnv's set-up, on the Fetch model edited by `_build_spec` instead of the XML as it is."""
        self.model = self._build_spec().compile()
        self.data = mujoco.MjData(self.model)
        self._model_names = self._utils.MujocoModelNames(self.model)
        self.model.vis.global_.offwidth = self.width
        self.model.vis.global_.offheight = self.height
        self._env_setup(initial_qpos=self.initial_qpos)
        self.initial_time = self.data.time
        self.initial_qpos = np.copy(self.data.qpos)
        self.initial_qvel = np.copy(self.data.qvel)

    def _build_spec(self) -> mujoco.MjSpec:
        """The Fetch model with object0 recoloured, two more blocks like it, and the destination markers."""
        spec = mujoco.MjSpec.from_file(self.fullpath)
        spec.delete(spec.site("target0"))
        block, joint, site = spec.geom("object0"), spec.joint("object0:joint"), spec.site("object0")
        block.material = ""
        block.rgba = COLOUR_RGBA[OBJECT_COLOURS[0]]
        for name, colour in zip(self.object_names[1:], OBJECT_COLOURS[1:], strict=True):
            body = spec.worldbody.add_body(name=name)
            body.add_joint(name=f"{name}:joint", type=joint.type, damping=joint.damping)
            body.add_geom(
                name=name,
                type=block.type,
                size=block.size,
                mass=block.mass,
                condim=block.condim,
                rgba=COLOUR_RGBA[colour],
            )
            body.add_site(name=name, size=site.size, rgba=(0.0, 0.0, 0.0, 0.0))
        # Placed on the table top; a site at its body's origin would be compiled as fixed there (site_sameframe).
        on_table = (*spec.body("table0").pos[:2], TABLE_TOP + MARKER_HALF_THICKNESS)
        for name in self.destination_names:
            spec.worldbody.add_site(
                name=name, type=self.marker_type, size=self.marker_size, rgba=MARKER_RGBA, pos=on_table
            )
        return spec

    # Episode -----------------------------------------------------------------------------------------------------

    def _reset_sim(self):
        """Restore the initial state, lay out blocks and markers, and draw this episode's instruction."""
        super()._reset_sim()  # also draws a position for object0, which the layout below replaces
        objects_xy, destinations_xy = self._sample_layout()
        heights = np.full((len(objects_xy), 1), self.height_offset)
        self._planned_facts = self._facts(
            np.hstack([objects_xy, heights]),
            np.hstack([destinations_xy, np.full((len(destinations_xy), 1), TABLE_TOP)]),
            OBJECT_COLOURS,
            robot_left=np.array([0.0, 1.0, 0.0]),  # gymnasium-robotics' Fetch faces +x
        )
        self._instructed = (
            int(self.np_random.integers(len(self.object_names))),
            int(self.np_random.integers(len(self.destination_names))),
        )
        options = [i for i in self.instructions() if (i.object, i.destination) == self._instructed_names()]
        self.instruction = options[int(self.np_random.integers(len(options)))]
        self._start_positions = self._object_positions()
        self._wrong_object = False
        return True

    def _sample_goal(self):
        """The instructed destination, at block-centre height."""
        return self._destination_goals()[self._instructed[1]].copy()

    def _sample_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """Draw block and destination xy positions until `_layout_ok` accepts them and all are in view; apply them."""
        for _ in range(LAYOUT_TRIES):
            objects, destinations = self._propose_layout()
            if self._layout_ok(objects, destinations):
                self._place(objects, destinations)
                if self._in_front_view():
                    return objects, destinations
        raise RuntimeError(f"{self.task}: no valid layout in {LAYOUT_TRIES} draws.")

    def _place(self, objects_xy: np.ndarray, destinations_xy: np.ndarray) -> None:
        """Move the blocks and the destination markers to these xy positions."""
        for name, xy in zip(self.object_names, objects_xy, strict=True):
            qpos = self._utils.get_joint_qpos(self.model, self.data, f"{name}:joint")
            qpos[:2] = xy
            self._utils.set_joint_qpos(self.model, self.data, f"{name}:joint", qpos)
        for name, xy in zip(self.destination_names, destinations_xy, strict=True):
            self.model.site(name).pos[:2] = xy
        self._mujoco.mj_forward(self.model, self.data)

    def _in_front_view(self) -> bool:
        """Whether the whole top of every block and every marker is unoccluded (the arm starts low)."""
        eye, _, _ = camera_axes(self.front_camera)
        half_sizes = [self.model.geom(name).size[2] for name in self.object_names]
        points = [
            position + [0.0, 0.0, half_size] + half_size * VIEW_GRID
            for position, half_size in zip(self._object_positions(), half_sizes, strict=True)
        ]
        points += [
            self.data.site(name).xpos + self.model.site(name).size[0] * VIEW_GRID
            for name in self.destination_names
        ]
        mocap = self.model.body("robot0:mocap").id  # its axis markers are hidden from the cameras
        for point in np.vstack(points):
            ray = point - eye
            distance = np.linalg.norm(ray)
            hit = mujoco.mj_ray(
                self.model, self.data, eye, ray / distance, None, True, mocap, np.zeros(1, np.int32)
            )
            if 0 <= hit < distance - VIEW_TOLERANCE:
                return False
        return True

    def _layout_ok(self, objects: np.ndarray, destinations: np.ndarray) -> bool:
        """Blocks apart from each other, from the destinations and the gripper, and apart in the front image."""
        pairs = np.triu_indices(len(objects), k=1)
        spacing = np.linalg.norm(objects[:, None] - objects[None], axis=-1)[pairs]
        to_destinations = np.linalg.norm(objects[:, None] - destinations[None], axis=-1)
        to_gripper = np.linalg.norm(objects - self.initial_gripper_xpos[:2], axis=1)
        points = np.hstack([objects, np.full((len(objects), 1), self.height_offset)])
        columns = image_x(points, self.front_camera)
        return (
            spacing.min() >= OBJECT_SPACING
            and to_destinations.min() >= self.destination_clearance
            and to_gripper.min() >= self.gripper_clearance
            and np.abs(columns[:, None] - columns[None])[pairs].min() >= IMAGE_SPACING
        )

    def step(self, action):
        """Fetch's step, with success judged for the instructed pair and the wrong-object outcome in `info`."""
        check_action(action, self.action_space)
        observation, reward, terminated, truncated, info = super().step(action)
        positions = self._object_positions()
        instructed_object, instructed_destination = self._instructed
        others = np.arange(len(positions)) != instructed_object
        displacement = np.linalg.norm(positions[others] - self._start_positions[others], axis=1)
        self._wrong_object |= bool((displacement > WRONG_OBJECT_DISPLACEMENT).any())
        at_destination = (
            np.linalg.norm(self._destination_goals() - positions[instructed_object], axis=1)
            < self.distance_threshold
        )
        info["is_success"] = np.float32(at_destination[instructed_destination] and not self._wrong_object)
        info["wrong_object"] = self._wrong_object
        info["wrong_destination"] = bool(np.delete(at_destination, instructed_destination).any())
        return observation, reward, terminated, truncated, info

    def _render_callback(self):
        """Nothing to move: the markers are placed at reset (Fetch would draw the goal, i.e. the answer)."""

    # Observations ------------------------------------------------------------------------------------------------

    def _get_obs(self):
        """Gripper state, then every block (position, relative position, rotation, velocities), then destinations."""
        grip_pos, _, _, gripper_state, _, _, _, grip_velp, gripper_vel = self.generate_mujoco_observations()
        parts = [grip_pos, gripper_state, grip_velp, gripper_vel]
        for name in self.object_names:
            position = self._utils.get_site_xpos(self.model, self.data, name)
            parts += [
                position,
                position - grip_pos,
                rotations.mat2euler(self._utils.get_site_xmat(self.model, self.data, name)),
                self._utils.get_site_xvelp(self.model, self.data, name) * self.dt - grip_velp,
                self._utils.get_site_xvelr(self.model, self.data, name) * self.dt,
            ]
        parts += [self.data.site(name).xpos for name in self.destination_names]
        return {
            "observation": np.concatenate(parts),
            "achieved_goal": self._object_positions()[self._instructed[0]],
            "desired_goal": self.goal.copy(),
        }

    def _object_positions(self) -> np.ndarray:
        return np.array([self.data.site(name).xpos for name in self.object_names])

    def _destination_goals(self) -> np.ndarray:
        """Where a block placed at each destination has its centre."""
        return np.array(
            [[*self.data.site(name).xpos[:2], self.height_offset] for name in self.destination_names]
        )

    # Instructions ------------------------------------------------------------------------------------------------

    def _instructed_names(self) -> tuple[str, str]:
        return self.object_names[self._instructed[0]], self.destination_names[self._instructed[1]]

    def _facts(
        self, object_points, destination_points, colours, robot_left: np.ndarray
    ) -> tuple[list[dict], list[dict]]:
        """What referring expressions can test about each block and destination (see `Referent.holds`)."""
        object_ranks = _ranks(image_x(object_points, self.front_camera))
        destination_ranks = _ranks(image_x(destination_points, self.front_camera))
        sides = {}
        if len(destination_points) > 1:
            leftness = np.asarray(destination_points) @ robot_left
            sides = {int(np.argmax(leftness)): "left", int(np.argmin(leftness)): "right"}
        objects = [{"colour": c, "image_rank": int(r)} for c, r in zip(colours, object_ranks, strict=True)]
        destinations = [
            {"image_rank": int(rank), "robot_side": sides.get(index)}
            for index, rank in enumerate(destination_ranks)
        ]
        return objects, destinations

    def scene_facts(self) -> tuple[list[dict], list[dict]]:
        """The facts of every block and destination (see `Referent.holds`) read back from the simulation: rendered
        colours, current positions, the robot's own axes."""
        names = list(COLOUR_RGBA)
        palette = np.array([COLOUR_RGBA[name] for name in names])
        colours = [
            names[int(np.argmin(np.linalg.norm(palette - self.model.geom(name).rgba, axis=1)))]
            for name in self.object_names
        ]
        robot_left = self.data.body(ROBOT_BASE).xmat.reshape(3, 3)[:, 1]
        destinations = np.array([self.data.site(name).xpos for name in self.destination_names])
        return self._facts(self._object_positions(), destinations, colours, robot_left)

    def instructions(self, instruction_set: str | None = None) -> list[Instruction]:
        """Every instruction of the set (default: the env's) that singles out one pair in this episode's layout."""
        instruction_set = instruction_set or self.instruction_set
        check_instruction_set(instruction_set, self.task)
        object_facts, destination_facts = self._planned_facts
        found = []
        for text, object_ref, destination_ref in MULTI_OBJECT_INSTRUCTIONS[self.task][
            instruction_set
        ].texts():
            objects, destinations = (
                _denoted(object_ref, object_facts),
                _denoted(destination_ref, destination_facts),
            )
            if len(objects) == 1 and len(destinations) == 1:
                found.append(
                    Instruction(text, self.object_names[objects[0]], self.destination_names[destinations[0]])
                )
        return found

    def resolve(self, text: str) -> tuple[str, str]:
        """The (object, destination) names that instruction `text` denotes in the current simulated scene.

        Raises a ValueError if `text` is no instruction of this task, or does not single out one block and one
        destination here.
        """
        if text not in self._meanings:
            raise ValueError(f"{text!r} is not an instruction of {self.task}.")
        object_ref, destination_ref = self._meanings[text]
        object_facts, destination_facts = self.scene_facts()
        objects, destinations = (
            _denoted(object_ref, object_facts),
            _denoted(destination_ref, destination_facts),
        )
        if len(objects) != 1 or len(destinations) != 1:
            raise ValueError(f"{text!r} does not single out one block and one destination in this scene.")
        return self.object_names[objects[0]], self.destination_names[destinations[0]]


class FetchPushMultiEnv(MultiObjectFetchEnv):
    """Push the instructed one of three coloured blocks onto the target disc (gripper blocked, as in FetchPush)."""

    task = "FetchPushMulti-v0"
    destination_names = ("target",)
    marker_type = mujoco.mjtGeom.mjGEOM_CYLINDER
    marker_size = (0.04, MARKER_HALF_THICKNESS, 0.0)
    destination_clearance = 0.1  # every block needs pushing
    gripper_clearance = 0.1  # the gripper starts at block height (as FetchPush keeps its block away from it)
    push_lane = 0.08  # other blocks stay this far from the line any block would be pushed along
    run_up = 0.08  # the pusher lines up this far behind a block

    def __init__(self, **kwargs):
        super().__init__(
            model_path=os.path.join("fetch", "push.xml"),
            block_gripper=True,
            gripper_extra_height=0.0,
            **kwargs,
        )

    def _propose_layout(self):
        """Blocks and target uniform in Fetch's own ranges around the gripper."""
        centre = self.initial_gripper_xpos[:2]
        objects = centre + self.np_random.uniform(
            -self.obj_range, self.obj_range, size=(len(OBJECT_COLOURS), 2)
        )
        target = centre + self.np_random.uniform(-self.target_range, self.target_range, size=(1, 2))
        return objects, target

    def _layout_ok(self, objects, destinations):
        """Also: each block could be pushed onto the target without touching another (whichever is instructed)."""
        if not super()._layout_ok(objects, destinations):
            return False
        target = destinations[0]
        for index, block in enumerate(objects):
            direction = (target - block) / np.linalg.norm(target - block)
            others = np.delete(objects, index, axis=0)
            if _segment_distance(others, block - self.run_up * direction, target).min() < self.push_lane:
                return False
        return True


class FetchPickPlaceZonesEnv(MultiObjectFetchEnv):
    """Put the instructed one of three coloured blocks into the instructed one of two zones (left / right)."""

    task = "FetchPickPlaceZones-v0"
    destination_names = ("zone0", "zone1")
    marker_type = mujoco.mjtGeom.mjGEOM_BOX
    marker_size = (0.055, 0.055, MARKER_HALF_THICKNESS)
    destination_clearance = 0.13  # outside the zones, with room for the fingers of a block being set down
    gripper_clearance = 0.0  # the gripper starts 20 cm up

    def __init__(self, **kwargs):
        super().__init__(
            model_path=os.path.join("fetch", "pick_and_place.xml"),
            block_gripper=False,
            gripper_extra_height=0.2,
            **kwargs,
        )

    def _propose_layout(self):
        """Blocks in the middle of the table, one zone on either side; which zone is where is random."""
        centre = self.initial_gripper_xpos[:2]
        objects = centre + self.np_random.uniform(-0.1, 0.1, size=(len(OBJECT_COLOURS), 2))
        sides = self.np_random.permutation([-1.0, 1.0])
        zones = centre + np.stack(
            [
                [self.np_random.uniform(-0.08, 0.08), side * self.np_random.uniform(0.17, 0.22)]
                for side in sides
            ]
        )
        return objects, zones
