"""sb3-dora: DORA (ICML 2024), debiased offline representation learning for fast online adaptation in
non-stationary dynamics, as a Stable-Baselines3 extension.

Importing it registers the ``nonstationary_envs`` environments with Gymnasium.
"""

import nonstationary_envs  # noqa: F401  (registers the Dora* env ids)
from sb3_dora.dora import DORA, DoraPolicy
from sb3_dora.encoders import (
    ContextEncoder,
    CorroEncoder,
    DoraEncoder,
    EscpEncoder,
    FocalEncoder,
    NoContextEncoder,
)
from sb3_dora.promptdt import PromptDT, PromptDTPolicy

__version__ = "0.1.0"

__all__ = [
    "DORA",
    "ContextEncoder",
    "CorroEncoder",
    "DoraEncoder",
    "DoraPolicy",
    "EscpEncoder",
    "FocalEncoder",
    "NoContextEncoder",
    "PromptDT",
    "PromptDTPolicy",
    "__version__",
]
