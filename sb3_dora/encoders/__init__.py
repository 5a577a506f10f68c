"""Context encoders: the pluggable "debiased feature extractor" mapping H-windows to task representations z."""

from sb3_dora.encoders.base import ContextEncoder
from sb3_dora.encoders.corro import CorroEncoder
from sb3_dora.encoders.dora import DoraEncoder
from sb3_dora.encoders.escp import EscpEncoder
from sb3_dora.encoders.focal import FocalEncoder
from sb3_dora.encoders.gru import GruWindowEncoder
from sb3_dora.encoders.no_context import NoContextEncoder

__all__ = [
    "ContextEncoder",
    "CorroEncoder",
    "DoraEncoder",
    "EscpEncoder",
    "FocalEncoder",
    "GruWindowEncoder",
    "NoContextEncoder",
]
