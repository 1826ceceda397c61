"""gymnasium-robotics Fetch tasks as a LeRobot env (`--env.type=fetch`), seen through a front and a wrist camera.

Observations follow what `lerobot.envs.utils.preprocess_observation` expects:
``{"pixels": {"front": HWC uint8, "wrist": HWC uint8}, "agent_pos": float32}``, which become
``observation.images.front``, ``observation.images.wrist`` and ``observation.state``. ``agent_pos`` is
the Fetch ``observation`` vector followed by the ``desired_goal``. Each episode carries a natural-language
``task_description`` picked from its reset seed (see `lerobot_mantis.envs.instructions`).

The multi-object tasks (`MULTI_OBJECT_TASKS`, `lerobot_mantis.envs.fetch_multi`) word their instruction from
the scene they lay out, and their ``agent_pos`` is the Fetch ``observation`` vector alone (every block and
destination in a fixed order): the desired goal would give away the instructed destination.
"""

import os
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature, parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_mantis.config_errors import raise_for_draccus
from lerobot_mantis.envs.instructions import check_instruction_set, instruction_for

HIDDEN_GEOM_GROUP = 3  # MuJoCo renders geom groups 0-2 by default
# Language-conditioned multi-object tasks, registered by entry point so that gymnasium-robotics (and with it
# mujoco) is only imported when one is made.
MULTI_OBJECT_ENTRY_POINTS = {
    "FetchPushMulti-v0": "lerobot_mantis.envs.fetch_multi:FetchPushMultiEnv",
    "FetchPickPlaceZones-v0": "lerobot_mantis.envs.fetch_multi:FetchPickPlaceZonesEnv",
    "FetchReachMulti-v0": "lerobot_mantis.envs.fetch_multi:FetchReachMultiEnv",
}
for _task, _entry_point in MULTI_OBJECT_ENTRY_POINTS.items():
    gym.register(_task, entry_point=_entry_point, max_episode_steps=50)
MULTI_OBJECT_TASKS = tuple(MULTI_OBJECT_ENTRY_POINTS)
# Length of `agent_pos` per task: the Fetch "observation" vector plus the 3-D desired goal; for the multi-object
# tasks gripper (10) + 3 blocks (15 each) + destinations (3 each), or gripper (10) + 3 targets (3 each).
STATE_DIMS = {
    "FetchReach-v4": 10 + 3,
    "FetchPush-v4": 25 + 3,
    "FetchPickAndPlace-v4": 25 + 3,
    "FetchPushMulti-v0": 10 + 3 * 15 + 3,
    "FetchPickPlaceZones-v0": 10 + 3 * 15 + 2 * 3,
    "FetchReachMulti-v0": 10 + 3 * 3,
}
SUPPORTED_TASKS = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4")  # the single-object tasks
# `--env.type=fetch` envs as LeRobot's `EnvConfig.create_envs` makes them: gym.make("lerobot_mantis/<task>") is
# `make_fetch_env(task, ...)`, without gymnasium's own wrappers around it.
PIXEL_ENV_NAMESPACE = "lerobot_mantis"
for _task in SUPPORTED_TASKS + MULTI_OBJECT_TASKS:
    gym.register(
        f"{PIXEL_ENV_NAMESPACE}/{_task}",
        entry_point="lerobot_mantis.envs.fetch:make_fetch_env",
        kwargs={"task": _task},
        order_enforce=False,
    )
# Closer than gymnasium-robotics' default view, so that the 5 cm block stays visible at 128 px, while still
# framing the whole object and goal range (targets up to 45 cm in the air included).
FRONT_CAMERA_CONFIG = {
    "distance": 1.0,
    "azimuth": 150.0,
    "elevation": -40.0,
    "lookat": np.array([1.3, 0.75, 0.55]),
}


def camera_axes(camera: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eye position, forward and image-right unit vectors of MuJoCo free camera `camera` (as mjv_updateCamera)."""
    azimuth, elevation = np.deg2rad(camera["azimuth"]), np.deg2rad(camera["elevation"])
    forward = np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    right = np.array([np.sin(azimuth), -np.cos(azimuth), 0.0])  # forward x world up, normalised
    return np.asarray(camera["lookat"]) - camera["distance"] * forward, forward, right


def image_x(points: np.ndarray, camera: dict) -> np.ndarray:
    """Horizontal image coordinate of world `points` (N, 3) in free camera `camera` (tan units, + right)."""
    eye, forward, right = camera_axes(camera)
    offset = np.asarray(points) - eye
    return offset @ right / (offset @ forward)


# The model's own `gripper_camera_rgb` sits 3.5 cm below the fingertips and ends up under the table top while
# grasping. Instead the wrist view is a camera 10 cm behind and 8 cm above the grip point, looking down past
# the fingers. Fetch never rotates its gripper, so following the grip point is a rigid wrist mount.
WRIST_CAMERA_CONFIG = {"distance": 0.2, "azimuth": 0.0, "elevation": -40.0}
WRIST_LOOKAT_OFFSET = np.array([0.05, 0.0, -0.05])  # from the grip point, below and ahead of the fingertips


def use_headless_gl() -> None:
    """Default MuJoCo to headless rendering (Mesa's software EGL works without a GPU) unless MUJOCO_GL is set.

    Called by the env factories before they import mujoco (which reads MUJOCO_GL once), rather than at import, so
    that loading the plugin leaves other MuJoCo users' renderer alone.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")


def check_task(task: str) -> None:
    """Raise a ValueError naming the valid tasks if `task` is not a supported Fetch id."""
    if task not in STATE_DIMS:
        raise ValueError(
            f"Unsupported Fetch task {task!r}. Valid tasks: {', '.join(STATE_DIMS)} "
            "(FetchSlide-v4 is not supported: no scripted expert solves it)."
        )


def check_action(action, space: gym.spaces.Box) -> None:
    """Refuse an action MuJoCo cannot simulate: another shape than `space`'s, or NaN/inf values (MuJoCo would
    reset the simulation mid-episode and the episode would go on from there)."""
    action = np.asarray(action)
    if action.shape != space.shape:
        raise ValueError(
            f"The Fetch env takes actions of shape {space.shape} (dx, dy, dz, gripper), got {action.shape}."
        )
    if not np.isfinite(action).all():
        raise ValueError(
            f"The action {action.tolist()} has NaN or inf values: a Fetch env takes finite values (clipped to "
            f"[{space.low[0]:g}, {space.high[0]:g}]). Check the policy that produced it (a diverged checkpoint "
            "gives NaN actions)."
        )


def check_policy_fps(env_fps: int) -> None:
    """Refuse to evaluate the policy named by ``--policy.path`` (how lerobot-eval finds it) on an env of another
    frame rate than its training data's (`dataset_fps`, recorded by lerobot-train): its chunks would play too fast
    or too slow. Skipped for a policy that recorded none, and in lerobot-train, whose dataset sets the rate."""
    policy_path = parser.get_path_arg("policy")
    if policy_path is None or parser.get_cli_overrides("dataset"):
        return
    overrides = parser.get_yaml_overrides("policy") + (parser.get_cli_overrides("policy") or [])
    trained_fps = getattr(
        PreTrainedConfig.from_pretrained(policy_path, cli_overrides=overrides), "dataset_fps", None
    )
    if trained_fps is not None and trained_fps != env_fps:
        raise ValueError(
            f"The policy {policy_path} was trained on {trained_fps} fps data but this Fetch env runs at {env_fps} "
            f"fps, so its action chunks would play {env_fps / trained_fps:.2g}x as fast as in its data. Train on "
            f"data recorded at {env_fps} fps (mantis-record records at the env's rate), or pass "
            f"--policy.dataset_fps={env_fps} to evaluate it anyway."
        )


class FetchPixelObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Replaces Fetch's state dict by front/wrist camera images plus a float32 state, and adds an instruction.

    The raw gymnasium-robotics observation dict of the latest step is kept in `last_raw_observation`
    for scripted experts. GL contexts are only created by the first reset, so building the env in a parent
    process (AsyncVectorEnv probes one for its spaces) opens none there. Non-finite actions are refused.
    """

    def __init__(self, env: gym.Env, wrist_size: int = 64, instruction_set: str = "id"):
        gym.utils.RecordConstructorArgs.__init__(self, wrist_size=wrist_size, instruction_set=instruction_set)
        super().__init__(env)
        self.task = env.spec.id
        self.instruction_set = instruction_set
        self.multi_object = self.task in MULTI_OBJECT_TASKS
        # A multi-object env words its instruction at reset, from the scene it lays out.
        self.task_description = "" if self.multi_object else instruction_for(self.task, 0, instruction_set)
        self.last_raw_observation: dict | None = None
        self.wrist_size = wrist_size
        # The observation is the rendered frames: the only render mode that gives them is rgb_array.
        self.metadata = {**env.metadata, "render_modes": ["rgb_array"]}
        self._wrist_renderer = None
        self._wrist_camera = None

        model = env.unwrapped.model
        # The offscreen framebuffer is sized from the front view; the wrist renderer needs room too.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, wrist_size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, wrist_size)
        # Hide the mocap target's 2 m long axis markers (visual-only geoms) from both cameras: they clutter the
        # images and would show the controller's target rather than the robot.
        model.geom_group[model.geom_bodyid == model.body("robot0:mocap").id] = HIDDEN_GEOM_GROUP
        front_shape = (env.unwrapped.height, env.unwrapped.width, 3)
        state_dim = env.observation_space["observation"].shape[0]
        if not self.multi_object:
            state_dim += env.observation_space["desired_goal"].shape[0]
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict(
                    {
                        "front": gym.spaces.Box(0, 255, front_shape, dtype=np.uint8),
                        "wrist": gym.spaces.Box(0, 255, (wrist_size, wrist_size, 3), dtype=np.uint8),
                    }
                ),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (state_dim,), dtype=np.float32),
            }
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the episode and pick its instruction from `seed` (or from the env's RNG when unseeded)."""
        observation, info = super().reset(seed=seed, options=options)
        if self.multi_object:
            self.task_description = self.env.unwrapped.instruction.text
        else:
            episode_seed = seed if seed is not None else int(self.np_random.integers(2**31))
            self.task_description = instruction_for(self.task, episode_seed, self.instruction_set)
        return observation, info

    def step(self, action):
        check_action(action, self.action_space)
        return super().step(action)

    def observation(self, observation: dict) -> dict:
        """Render both cameras and build the flat state for the current simulator state."""
        self.last_raw_observation = observation
        parts = (
            [observation["observation"]]
            if self.multi_object
            else [observation["observation"], observation["desired_goal"]]
        )
        state = np.concatenate(parts).astype(np.float32)
        return {"pixels": {"front": self.render(), "wrist": self._render_wrist()}, "agent_pos": state}

    def render(self) -> np.ndarray:
        """The front camera frame, HWC uint8 (contiguous: MuJoCo's renderer returns a flipped view)."""
        return np.ascontiguousarray(self.env.render())

    def _render_wrist(self) -> np.ndarray:
        data = self.env.unwrapped.data
        if self._wrist_renderer is None:
            import mujoco

            self._wrist_renderer = mujoco.Renderer(self.env.unwrapped.model, self.wrist_size, self.wrist_size)
            self._wrist_camera = mujoco.MjvCamera()
            for name, value in WRIST_CAMERA_CONFIG.items():
                setattr(self._wrist_camera, name, value)
        self._wrist_camera.lookat[:] = data.site("robot0:grip").xpos + WRIST_LOOKAT_OFFSET
        # Rendered after the front view, whose render callback has already moved the target site.
        self._wrist_renderer.update_scene(data, camera=self._wrist_camera)
        return self._wrist_renderer.render()

    def close(self):
        if self._wrist_renderer is not None:
            self._wrist_renderer.close()
            self._wrist_renderer = None
        super().close()


def make_fetch_env(
    task: str,
    front_size: int = 128,
    wrist_size: int = 64,
    episode_length: int = 50,
    instruction_set: str = "id",
) -> FetchPixelObservation:
    """Build one pixel Fetch env (module-level so that AsyncVectorEnv can pickle it to its workers)."""
    use_headless_gl()
    import gymnasium_robotics  # noqa: F401  (registers the Fetch ids in this process)

    check_task(task)
    check_instruction_set(instruction_set, task)
    # Multi-object envs choose their instruction themselves; single-object ones get it from the wrapper.
    multi_object_kwargs = {"instruction_set": instruction_set} if task in MULTI_OBJECT_TASKS else {}
    env = gym.make(
        task,
        render_mode="rgb_array",
        width=front_size,
        height=front_size,
        max_episode_steps=episode_length,
        default_camera_config=FRONT_CAMERA_CONFIG,
        disable_env_checker=True,
        **multi_object_kwargs,
    )
    return FetchPixelObservation(env, wrist_size=wrist_size, instruction_set=instruction_set)


@EnvConfig.register_subclass("fetch")
@dataclass
class FetchEnv(EnvConfig):
    """LeRobot config for the pixel Fetch envs: ``--env.type=fetch --env.task=FetchPush-v4``."""

    task: str = "FetchPush-v4"
    fps: int = 25
    episode_length: int = 50
    front_size: int = 128
    wrist_size: int = 64
    # Single-object tasks: "id" (training paraphrases) or "heldout" (unseen paraphrases). Multi-object tasks: "id",
    # "paraphrase" (unseen wordings) or "reasoning" (references needing knowledge or inference).
    instruction_set: str = "id"

    def __post_init__(self):
        try:
            self._validate()
        except ValueError as error:
            raise_for_draccus(error)
            raise
        camera_sizes = {"front": self.front_size, "wrist": self.wrist_size}
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIMS[self.task],)),
            **{
                f"pixels/{camera}": PolicyFeature(type=FeatureType.VISUAL, shape=(size, size, 3))
                for camera, size in camera_sizes.items()
            },
        }
        self.features_map = {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            **{f"pixels/{camera}": f"{OBS_IMAGES}.{camera}" for camera in camera_sizes},
        }

    def _validate(self) -> None:
        check_task(self.task)
        check_instruction_set(self.instruction_set, self.task)
        for name in ("front_size", "wrist_size", "episode_length", "fps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"--env.{name} must be a positive integer, got {getattr(self, name)}.")

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict:
        """LeRobot's vector envs of this task, once the policy to evaluate is known to act at this env's rate."""
        check_policy_fps(self.fps)
        return super().create_envs(n_envs, use_async_envs)

    @property
    def gym_kwargs(self) -> dict:
        """Keyword arguments of `make_fetch_env` besides the task."""
        return {
            "front_size": self.front_size,
            "wrist_size": self.wrist_size,
            "episode_length": self.episode_length,
            "instruction_set": self.instruction_set,
        }

    @property
    def package_name(self) -> str:
        """What LeRobot's `create_envs` imports when `gym_id` is not registered yet (importing registers it)."""
        return "lerobot_mantis.envs"

    @property
    def gym_id(self) -> str:
        """The pixel env's gymnasium id (`make_fetch_env` of the task), made by LeRobot's `create_envs`."""
        return f"{PIXEL_ENV_NAMESPACE}/{self.task}"
