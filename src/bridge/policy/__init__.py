"""BRIDGE policy: experts, the gated policy, switching, pre/post-processing, save/load."""

from bridge.policy.bridge_policy import BridgePolicy, DiffusionExpert
from bridge.policy.config import (
    AdapterConfig,
    EncoderConfig,
    ExpertConfig,
    HeadConfig,
    PolicyConfig,
    RouterConfig,
    SwitchingConfig,
    support_expert_config,
)
from bridge.policy.interface import Policy, PolicyOutput
from bridge.policy.processor import ExpertProcessor
from bridge.policy.switching import Switcher

__all__ = [
    "AdapterConfig", "BridgePolicy", "DiffusionExpert", "EncoderConfig", "ExpertConfig", "ExpertProcessor",
    "HeadConfig", "PolicyConfig", "Policy", "PolicyOutput", "RouterConfig", "Switcher", "SwitchingConfig",
    "support_expert_config",
]
