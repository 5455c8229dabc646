"""The RLPD learner: networks (encoders, ensemble critic, actor), the agent and its pure updates, DrQ.

Imports nothing above itself (no policy, training, envs, buffer or hardware): acting goes through
`symmgrid_mjx.policy.policy_apply`.
"""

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
    init_agent,
    select_observations,
    update,
    update_actor,
    update_critic,
)

__all__ = [
    "AgentConfig", "NetworkConfig", "PolicyParams", "RLPDAgent", "augment_observations", "init_agent",
    "load_params", "load_trunk_weights", "random_shift", "save_params", "select_observations", "update",
    "update_actor", "update_critic",
]
