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

`FetchReachMultiEnv` (``FetchReachMulti-v0``) tests the instruction without manipulation: three coloured targets
float in Fetch Reach's goal range and the instruction names one (no destination). ``info["is_success"]`` is the
gripper within 5 cm of the named target, and ``info["wrong_object"]`` latches once it comes within 5 cm of another
(so that sweeping through every target does not count as success).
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
REACH_QPOS = {"robot0:slide0": 0.4049, "robot0:slide1": 0.48, "robot0:slide2": 0.0}  # as in FetchReach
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
    """An instruction and its ground truth: the names of the block to move (or target to reach) and of its
    destination (None where the task has none)."""

    text: str
    object: str
    destination: str | None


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
    """Distance of each point (2-D or 3-D) to the segment from `start` to `end`."""
    along = end - start
    t = np.clip((points - start) @ along / max(along @ along, 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (start + t[:, None] * along), axis=1)


def _instruction_meanings(task: str) -> dict[str, tuple[Referent, Referent | None]]:
    """Every instruction text of `task` (all sets) mapped to its (object, destination) referents."""
    meanings = {}
    for name, instructions in MULTI_OBJECT_INSTRUCTIONS[task].items():
        for text, object_ref, destination_ref in instructions.texts():
            if meanings.get(text, (object_ref, destination_ref)) != (object_ref, destination_ref):
                raise ValueError(f"{task}: {text!r} ({name} set) has two meanings in the instruction table.")
            meanings[text] = (object_ref, destination_ref)
    return meanings


class InstructedFetchEnv(MujocoFetchEnv):
    """Coloured items (blocks or targets) and destination markers laid out at random, and an instruction naming one
    item (and one destination, where the task has destinations).

    Subclasses choose the Fetch model and its edits (`_edit_spec`), how a layout is drawn (`_propose_layout`,
    `_layout_ok`, `_place`, `_layout_points`), the points the front camera must see (`_view_points`), the items'
    rendered colours (`_rgba`), the observation and the outcome of a step (`_outcome`).
    """

    task: str  # the id it is registered under, a key of MULTI_OBJECT_INSTRUCTIONS
    object_names: tuple[str, ...]  # the items an instruction can name, coloured as OBJECT_COLOURS
    destination_names: tuple[str, ...] = ()

    def __init__(
        self,
        instruction_set: str = "id",
        default_camera_config: dict = FRONT_CAMERA_CONFIG,
        reward_type: str = "sparse",
        **fetch_kwargs,
    ):
        check_instruction_set(instruction_set, self.task)
        self.instruction_set = instruction_set
        # "Left", "right" and image ranks are as this camera sees them; layouts keep the items apart in its image.
        self.front_camera = default_camera_config
        self.instruction: Instruction | None = None  # drawn by every reset
        self._meanings = _instruction_meanings(self.task)
        self._instructed: tuple[int, int | None] = (0, 0 if self.destination_names else None)
        self._planned_facts: tuple[list[dict], list[dict]] = ([], [])
        self._wrong_object = False
        super().__init__(reward_type=reward_type, default_camera_config=default_camera_config, **fetch_kwargs)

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
        """The Fetch model without its goal sphere (it would give the instructed destination away), as edited by
        `_edit_spec`."""
        spec = mujoco.MjSpec.from_file(self.fullpath)
        spec.delete(spec.site("target0"))
        self._edit_spec(spec)
        return spec

    # Episode -----------------------------------------------------------------------------------------------------

    def _reset_sim(self):
        """Restore the initial state, lay out the scene, and draw this episode's instruction."""
        super()._reset_sim()
        object_points, destination_points = self._sample_layout()
        self._planned_facts = self._facts(
            object_points,
            destination_points,
            OBJECT_COLOURS,
            robot_left=np.array([0.0, 1.0, 0.0]),  # gymnasium-robotics' Fetch faces +x
        )
        self._instructed = (
            int(self.np_random.integers(len(self.object_names))),
            int(self.np_random.integers(len(self.destination_names))) if self.destination_names else None,
        )
        options = [i for i in self.instructions() if (i.object, i.destination) == self._instructed_names()]
        self.instruction = options[int(self.np_random.integers(len(options)))]
        self._wrong_object = False
        return True

    def _sample_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """Draw layouts until `_layout_ok` accepts one and all is in view; apply it and return its planned item
        and destination centres (`_layout_points`)."""
        for _ in range(LAYOUT_TRIES):
            objects, destinations = self._propose_layout()
            if self._layout_ok(objects, destinations):
                self._place(objects, destinations)
                if self._in_front_view():
                    return self._layout_points(objects, destinations)
        raise RuntimeError(f"{self.task}: no valid layout in {LAYOUT_TRIES} draws.")

    def _in_front_view(self) -> bool:
        """Whether every point of `_view_points` is unoccluded from the front camera."""
        eye, _, _ = camera_axes(self.front_camera)
        mocap = self.model.body("robot0:mocap").id  # its axis markers are hidden from the cameras
        for point in self._view_points():
            ray = point - eye
            distance = np.linalg.norm(ray)
            hit = mujoco.mj_ray(
                self.model, self.data, eye, ray / distance, None, True, mocap, np.zeros(1, np.int32)
            )
            if 0 <= hit < distance - VIEW_TOLERANCE:
                return False
        return True

    def _marker_view_points(self) -> list[np.ndarray]:
        """Points across each destination marker."""
        return [
            self.data.site(name).xpos + self.model.site(name).size[0] * VIEW_GRID
            for name in self.destination_names
        ]

    def _images_apart(self, points: np.ndarray) -> bool:
        """Whether the points' columns in the front image are at least IMAGE_SPACING apart."""
        columns = image_x(points, self.front_camera)
        pairs = np.triu_indices(len(points), k=1)
        return np.abs(columns[:, None] - columns[None])[pairs].min() >= IMAGE_SPACING

    def step(self, action):
        """Fetch's step, with the instruction's outcome (`_outcome`) in `info`."""
        check_action(action, self.action_space)
        observation, reward, terminated, truncated, info = super().step(action)
        info.update(self._outcome())
        return observation, reward, terminated, truncated, info

    def _render_callback(self):
        """Nothing to move: the markers are placed at reset (Fetch would draw the goal, i.e. the answer)."""

    def _object_positions(self) -> np.ndarray:
        return np.array([self.data.site(name).xpos for name in self.object_names])

    # Instructions ------------------------------------------------------------------------------------------------

    def _instructed_names(self) -> tuple[str, str | None]:
        destination = self._instructed[1]
        return self.object_names[self._instructed[0]], (
            None if destination is None else self.destination_names[destination]
        )

    def _facts(
        self, object_points, destination_points, colours, robot_left: np.ndarray
    ) -> tuple[list[dict], list[dict]]:
        """What referring expressions can test about each item and destination (see `Referent.holds`)."""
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
        """The facts of every item and destination (see `Referent.holds`) read back from the simulation: rendered
        colours, current positions, the robot's own axes."""
        names = list(COLOUR_RGBA)
        palette = np.array([COLOUR_RGBA[name] for name in names])
        colours = [
            names[int(np.argmin(np.linalg.norm(palette - self._rgba(name), axis=1)))]
            for name in self.object_names
        ]
        robot_left = self.data.body(ROBOT_BASE).xmat.reshape(3, 3)[:, 1]
        destinations = np.array([self.data.site(name).xpos for name in self.destination_names]).reshape(-1, 3)
        return self._facts(self._object_positions(), destinations, colours, robot_left)

    def _single_out(
        self, object_ref: Referent, destination_ref: Referent | None, facts: tuple[list[dict], list[dict]]
    ) -> tuple[str, str | None] | None:
        """The (object, destination) names the referents single out given `facts`, or None."""
        objects = _denoted(object_ref, facts[0])
        destinations = [None] if destination_ref is None else _denoted(destination_ref, facts[1])
        if len(objects) != 1 or len(destinations) != 1:
            return None
        destination = None if destinations[0] is None else self.destination_names[destinations[0]]
        return self.object_names[objects[0]], destination

    def instructions(self, instruction_set: str | None = None) -> list[Instruction]:
        """Every instruction of the set (default: the env's) that singles out one pair in this episode's layout."""
        instruction_set = instruction_set or self.instruction_set
        check_instruction_set(instruction_set, self.task)
        found = []
        for text, object_ref, destination_ref in MULTI_OBJECT_INSTRUCTIONS[self.task][
            instruction_set
        ].texts():
            named = self._single_out(object_ref, destination_ref, self._planned_facts)
            if named is not None:
                found.append(Instruction(text, *named))
        return found

    def resolve(self, text: str) -> tuple[str, str | None]:
        """The (object, destination) names that instruction `text` denotes in the current simulated scene (the
        destination is None in a task without destinations).

        Raises a ValueError if `text` is no instruction of this task, or does not single out one item (and one
        destination) here.
        """
        if text not in self._meanings:
            raise ValueError(f"{text!r} is not an instruction of {self.task}.")
        named = self._single_out(*self._meanings[text], self.scene_facts())
        if named is None:
            kinds = "one block and one destination" if self.destination_names else "one target"
            raise ValueError(f"{text!r} does not single out {kinds} in this scene.")
        return named


class MultiObjectFetchEnv(InstructedFetchEnv):
    """Three coloured blocks, destination markers and an instruction naming one block and one destination.

    Subclasses choose the Fetch model, the destinations (``destination_names``, marker geometry) and how a
    layout is drawn (`_propose_layout`, `_layout_ok`).
    """

    object_names = tuple(f"object{index}" for index in range(len(OBJECT_COLOURS)))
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
        self._start_positions = np.zeros((len(self.object_names), 3))
        # Spread along the back of the table while the arm moves into its start pose; every reset moves them.
        parked = {
            f"{name}:joint": [1.15, 0.53 + 0.22 * index, TABLE_TOP, 1.0, 0.0, 0.0, 0.0]
            for index, name in enumerate(self.object_names)
        }
        super().__init__(
            instruction_set=instruction_set,
            default_camera_config=default_camera_config,
            reward_type=reward_type,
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
            **kwargs,
        )

    # Model -------------------------------------------------------------------------------------------------------

    def _edit_spec(self, spec: mujoco.MjSpec) -> None:
        """object0 recoloured, two more blocks like it, and the destination markers."""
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

    def _rgba(self, name: str) -> np.ndarray:
        return self.model.geom(name).rgba

    # Episode -----------------------------------------------------------------------------------------------------

    def _reset_sim(self):
        """Lay out blocks and markers and draw the instruction (super()._reset_sim also draws a position for object0,
        which the layout replaces); remember where the blocks start."""
        super()._reset_sim()
        self._start_positions = self._object_positions()
        return True

    def _sample_goal(self):
        """The instructed destination, at block-centre height."""
        return self._destination_goals()[self._instructed[1]].copy()

    def _layout_points(
        self, objects_xy: np.ndarray, destinations_xy: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Block centres and destination centres (on the table) of a layout of xy positions."""
        return (
            np.hstack([objects_xy, np.full((len(objects_xy), 1), self.height_offset)]),
            np.hstack([destinations_xy, np.full((len(destinations_xy), 1), TABLE_TOP)]),
        )

    def _place(self, objects_xy: np.ndarray, destinations_xy: np.ndarray) -> None:
        """Move the blocks and the destination markers to these xy positions."""
        for name, xy in zip(self.object_names, objects_xy, strict=True):
            qpos = self._utils.get_joint_qpos(self.model, self.data, f"{name}:joint")
            qpos[:2] = xy
            self._utils.set_joint_qpos(self.model, self.data, f"{name}:joint", qpos)
        for name, xy in zip(self.destination_names, destinations_xy, strict=True):
            self.model.site(name).pos[:2] = xy
        self._mujoco.mj_forward(self.model, self.data)

    def _view_points(self) -> np.ndarray:
        """Points across the top of every block and every marker (the arm starts low)."""
        half_sizes = [self.model.geom(name).size[2] for name in self.object_names]
        points = [
            position + [0.0, 0.0, half_size] + half_size * VIEW_GRID
            for position, half_size in zip(self._object_positions(), half_sizes, strict=True)
        ]
        return np.vstack(points + self._marker_view_points())

    def _layout_ok(self, objects: np.ndarray, destinations: np.ndarray) -> bool:
        """Blocks apart from each other, from the destinations and the gripper, and apart in the front image."""
        pairs = np.triu_indices(len(objects), k=1)
        spacing = np.linalg.norm(objects[:, None] - objects[None], axis=-1)[pairs]
        to_destinations = np.linalg.norm(objects[:, None] - destinations[None], axis=-1)
        to_gripper = np.linalg.norm(objects - self.initial_gripper_xpos[:2], axis=1)
        points = np.hstack([objects, np.full((len(objects), 1), self.height_offset)])
        return (
            spacing.min() >= OBJECT_SPACING
            and to_destinations.min() >= self.destination_clearance
            and to_gripper.min() >= self.gripper_clearance
            and self._images_apart(points)
        )

    def _outcome(self) -> dict:
        """Success for the instructed pair, and the wrong-object and wrong-destination outcomes."""
        positions = self._object_positions()
        instructed_object, instructed_destination = self._instructed
        others = np.arange(len(positions)) != instructed_object
        displacement = np.linalg.norm(positions[others] - self._start_positions[others], axis=1)
        self._wrong_object |= bool((displacement > WRONG_OBJECT_DISPLACEMENT).any())
        at_destination = (
            np.linalg.norm(self._destination_goals() - positions[instructed_object], axis=1)
            < self.distance_threshold
        )
        return {
            "is_success": np.float32(at_destination[instructed_destination] and not self._wrong_object),
            "wrong_object": self._wrong_object,
            "wrong_destination": bool(np.delete(at_destination, instructed_destination).any()),
        }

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

    def _destination_goals(self) -> np.ndarray:
        """Where a block placed at each destination has its centre."""
        return np.array(
            [[*self.data.site(name).xpos[:2], self.height_offset] for name in self.destination_names]
        )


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


class FetchReachMultiEnv(InstructedFetchEnv):
    """Reach the instructed one of three coloured targets (FetchReach's robot, gripper blocked, goal range).

    The targets are visual-only spheres, placed at random in Fetch Reach's goal range (±15 cm around the gripper's
    start, in the air above the table). The raw observation's ``achieved_goal`` is the grip point and its
    ``desired_goal`` the instructed target, as in FetchReach; its ``observation`` is the gripper state followed by
    every target's position, in a fixed order.
    """

    task = "FetchReachMulti-v0"
    object_names = tuple(f"target{index}" for index in range(len(OBJECT_COLOURS)))
    target_radius = 0.025  # as wide as a block, so its colour shows at 128 px (FetchReach's own sphere: 0.02)
    target_spacing = 0.1  # between target centres: no point is within the 5 cm threshold of two
    gripper_clearance = 0.1  # target to the gripper's start: every episode needs a reach
    table_clearance = 0.03  # between a target's bottom and the table top
    # Other targets stay this far from the straight line from the gripper's start to any target (the expert's path):
    # 2 cm beyond the 5 cm threshold at which passing one counts as reaching it.
    reach_lane = 0.07

    def __init__(self, **kwargs):
        super().__init__(
            model_path=os.path.join("fetch", "reach.xml"),
            has_object=False,
            block_gripper=True,
            n_substeps=20,
            gripper_extra_height=0.2,
            target_in_the_air=True,
            target_offset=0.0,
            obj_range=0.15,
            target_range=0.15,
            distance_threshold=0.05,
            initial_qpos=REACH_QPOS,
            **kwargs,
        )

    def _edit_spec(self, spec: mujoco.MjSpec) -> None:
        """Three coloured target spheres (sites: seen, never touched)."""
        # Off the world origin: a site there would be compiled as fixed (site_sameframe) and not follow `_place`.
        above_table = (*spec.body("table0").pos[:2], TABLE_TOP + 0.1)
        for name, colour in zip(self.object_names, OBJECT_COLOURS, strict=True):
            spec.worldbody.add_site(
                name=name,
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=(self.target_radius, 0.0, 0.0),
                rgba=COLOUR_RGBA[colour],
                pos=above_table,
            )

    def _rgba(self, name: str) -> np.ndarray:
        return self.model.site(name).rgba

    def _sample_goal(self):
        """The instructed target."""
        return self._object_positions()[self._instructed[0]].copy()

    def _propose_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """Targets uniform in FetchReach's goal range around the gripper's start; no destinations."""
        centre = self.initial_gripper_xpos[:3]
        targets = centre + self.np_random.uniform(
            -self.target_range, self.target_range, size=(len(self.object_names), 3)
        )
        return targets, np.zeros((0, 3))

    def _layout_ok(self, targets: np.ndarray, destinations: np.ndarray) -> bool:
        """Targets apart, clear of the gripper's start and the table, apart in the front image, and each reachable in
        a straight line that passes no other."""
        pairs = np.triu_indices(len(targets), k=1)
        spacing = np.linalg.norm(targets[:, None] - targets[None], axis=-1)[pairs]
        start = self.initial_gripper_xpos[:3]
        if (
            spacing.min() < self.target_spacing
            or np.linalg.norm(targets - start, axis=1).min() < self.gripper_clearance
            or targets[:, 2].min() - self.target_radius < TABLE_TOP + self.table_clearance
            or not self._images_apart(targets)
        ):
            return False
        return all(
            _segment_distance(np.delete(targets, index, axis=0), start, target).min() >= self.reach_lane
            for index, target in enumerate(targets)
        )

    def _place(self, targets: np.ndarray, destinations: np.ndarray) -> None:
        """Move the target spheres to these positions."""
        for name, position in zip(self.object_names, targets, strict=True):
            self.model.site(name).pos[:] = position
        self._mujoco.mj_forward(self.model, self.data)

    def _layout_points(self, targets: np.ndarray, destinations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return targets, destinations

    def _view_points(self) -> np.ndarray:
        """Points across every target's horizontal section."""
        return np.vstack([position + self.target_radius * VIEW_GRID for position in self._object_positions()])

    def _outcome(self) -> dict:
        """Success at the instructed target; the wrong-object outcome latches at any other."""
        grip = self._utils.get_site_xpos(self.model, self.data, "robot0:grip")
        near = np.linalg.norm(self._object_positions() - grip, axis=1) < self.distance_threshold
        instructed = self._instructed[0]
        self._wrong_object |= bool(np.delete(near, instructed).any())
        return {
            "is_success": np.float32(near[instructed] and not self._wrong_object),
            "wrong_object": self._wrong_object,
        }

    def _get_obs(self):
        """Gripper position, finger state and velocities, then every target's position."""
        grip_pos, _, _, gripper_state, _, _, _, grip_velp, gripper_vel = self.generate_mujoco_observations()
        return {
            "observation": np.concatenate(
                [grip_pos, gripper_state, grip_velp, gripper_vel, self._object_positions().ravel()]
            ),
            "achieved_goal": grip_pos.copy(),
            "desired_goal": self.goal.copy(),
        }
