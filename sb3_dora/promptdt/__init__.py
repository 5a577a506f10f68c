"""Prompt-DT, the paper's prompt-based baseline, as an SB3 algorithm (``sb3_dora.PromptDT``)."""

from sb3_dora.promptdt.policies import PromptDecisionTransformer, PromptDTPolicy
from sb3_dora.promptdt.promptdt import PromptDT

__all__ = ["PromptDT", "PromptDTPolicy", "PromptDecisionTransformer"]
