"""The policy of a config built on the meta device: its modules, parameter names and shapes, without weights.

`mantis-push` counts the parts for the model card from it, `mantis-convert-official` checks the official
checkpoint's keys and shapes against it.
"""

import copy

import torch

from lerobot_mantis.configuration_mantis import MantisConfig
from lerobot_mantis.modeling_mantis import MantisPolicy


def meta_policy(config: MantisConfig):
    """The policy of ``config`` built on the meta device: its modules, keys and shapes, no weights and no download.

    The part configs must be set (as in every saved checkpoint); the offline tokenizer stands in for Qwen's
    processor, which holds no parameters and gives the same embedding rows.
    """
    config = copy.deepcopy(config)
    config.processor_name = None
    with torch.device("meta"):
        return MantisPolicy(config)
