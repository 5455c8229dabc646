"""The RLPD learner: networks (encoders, ensemble critic, actor), the agent and its pure updates, DrQ."""

from symmgrid_mjx.agents.augment import augment_observations, random_shift
from symmgrid_mjx.agents.networks import (
    NetworkConfig,
    PolicyParams,
    load_params,
    load_trunk_weights,
    save_params,
)
from symmgrid_mjx.agents.rlpd import (
    AgentConfig,
    RLPDAgent,
    sample_actions,
    update,
    update_actor,
    update_critic,
)

__all__ = [
    "AgentConfig", "NetworkConfig", "PolicyParams", "RLPDAgent", "augment_observations", "load_params",
    "load_trunk_weights", "random_shift", "sample_actions", "save_params", "update", "update_actor",
    "update_critic",
]
