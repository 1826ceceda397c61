"""The installed distribution is what LeRobot's plugin discovery looks for."""

import importlib
import importlib.metadata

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
