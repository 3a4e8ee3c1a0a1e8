"""The computer <-> MCU wire format (docs/protocol.md), mirror of mcu/protocol.[ch] and mcu/cobs.[ch].

    cobs      COBS encode/decode into caller-owned buffers
    frame     header, CRC, frame builders, the streaming Decoder and its verdicts
    messages  message types, payload sizes and layouts, setpoint units, typed MCU records
    params    the parameter table and the PARAM_ACK rules
    status    MCU states, fault bits, telemetry flags, board ids
    errors    ProtocolError, CobsError

Every public name of the modules is re-exported here, so `from firmware import protocol as P`
then `P.encode_frame(...)` works; the shared vectors in tests/vectors/frames.txt hold C and Python
to the spec.
"""
from __future__ import annotations

from firmware.protocol import cobs, errors, frame, messages, params, status
from firmware.protocol.cobs import *      # noqa: F401,F403
from firmware.protocol.errors import *    # noqa: F401,F403
from firmware.protocol.frame import *     # noqa: F401,F403
from firmware.protocol.messages import *  # noqa: F401,F403
from firmware.protocol.params import *    # noqa: F401,F403
from firmware.protocol.status import *    # noqa: F401,F403

__all__ = [*cobs.__all__, *errors.__all__, *frame.__all__, *messages.__all__, *params.__all__,
           *status.__all__]
