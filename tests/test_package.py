"""The installed distribution is what LeRobot's plugin discovery looks for."""

import importlib
import importlib.metadata

from fresh_python import run_without_mujoco_gl
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.import_utils import register_third_party_plugins


def test_distribution_name_is_the_discovery_module():
    distribution = importlib.metadata.distribution("lerobot_policy_mantis")
    assert distribution.metadata["Name"] == "lerobot_policy_mantis"
    assert importlib.import_module(distribution.metadata["Name"]).lerobot_mantis.__name__ == "lerobot_mantis"


def test_lerobot_discovery_registers_policy_and_env_types():
    register_third_party_plugins()
    assert PreTrainedConfig.get_choice_class("mantis").__name__ == "MantisConfig"
    assert EnvConfig.get_choice_class("fetch").__name__ == "FetchEnv"


def test_importing_the_plugin_registers_no_optimizer_hook_and_leaves_mujoco_gl_alone():
    """Every LeRobot CLI imports every installed plugin, so importing Mantis must only register its classes."""
    code = (
        "import os; from torch.optim import optimizer as o; "
        "hooks = lambda: len(o._global_optimizer_pre_hooks) + len(o._global_optimizer_post_hooks); before = hooks(); "
        "from lerobot.utils.import_utils import register_third_party_plugins; register_third_party_plugins(); "
        "import lerobot_mantis.modeling_mantis, lerobot_mantis.datagen.record, lerobot_mantis.tools.push; "
        "print(hooks() - before, os.environ.get('MUJOCO_GL'))"
    )
    assert run_without_mujoco_gl(code)[-2:] == ["0", "None"]
