"""The DORA algorithm and its policy, in the layout of ``sb3_contrib/<algo>/``."""

from sb3_dora.dora.dora import DORA
from sb3_dora.dora.policies import DoraPolicy

__all__ = ["DORA", "DoraPolicy"]
