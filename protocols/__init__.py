"""Pure data: the messages, key space and codecs the fleet speaks. No I/O, no numpy.

Submodules: :mod:`protocols.messages` (payload models), :mod:`protocols.keys` (key space and
QoS table), :mod:`protocols.codec` (wire encodings), :mod:`protocols.errors` (error tree),
:mod:`protocols.arduino_link` (serial frames to the Arduino), :mod:`protocols.scip` (Hokuyo
SCIP 2.0). The written spec is ``protocols/README.md``.
"""

from protocols.codec import decode, encode
from protocols.errors import ConvoyError, DecodeError, KeySpaceError, ProtocolError
from protocols.messages import SCHEMA_VERSION, Message

__all__ = [
    "SCHEMA_VERSION",
    "ConvoyError",
    "DecodeError",
    "KeySpaceError",
    "Message",
    "ProtocolError",
    "decode",
    "encode",
]
