"""Serial LiDAR sources: protocol decoders (LD06 / LD19, Unitree L2) and the pyserial frame source."""

from __future__ import annotations

from dinoreg_edge.devices.lidar.ldrobot import LD06Decoder, crc8_ldrobot
from dinoreg_edge.devices.lidar.packets import LidarPacket, PacketDecoder, StreamDecoder
from dinoreg_edge.devices.lidar.source import LidarError, SerialLidarSource, make_decoder
from dinoreg_edge.devices.lidar.unitree import UnitreeL2Decoder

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
