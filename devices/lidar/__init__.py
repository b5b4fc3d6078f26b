"""Serial LiDAR sources: protocol decoders (LD06 / LD19, Unitree L2) and the pyserial frame source."""
from __future__ import annotations

from .ldrobot import LD06Decoder, crc8_ldrobot
from .packets import LidarPacket, PacketDecoder, StreamDecoder
from .source import LidarError, SerialLidarSource, make_decoder
from .unitree import UnitreeL2Decoder

__all__ = [
    "LD06Decoder",
    "LidarError",
    "LidarPacket",
    "PacketDecoder",
    "SerialLidarSource",
    "StreamDecoder",
    "UnitreeL2Decoder",
    "crc8_ldrobot",
    "make_decoder",
]
