"""Context encoders: the pluggable "debiased feature extractor" mapping H-windows to task representations z."""

from sb3_dora.encoders.base import ContextEncoder
from sb3_dora.encoders.dora import DoraEncoder

__all__ = ["ContextEncoder", "DoraEncoder"]
