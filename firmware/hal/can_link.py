"""CAN backend of the MCU link: python-can, one message per CAN frame (docs/protocol.md, "CAN mapping").

`[link] kind = "can"` with `interface` (socketcan, slcan, virtual, or any python-can interface),
`channel` (can0, /dev/ttyACM0, a pty), `bitrate` and `node_id`. The base class (firmware/hal/link.py)
owns seq numbers, records, counters and reconnects; this backend maps messages to frames
(firmware/can_map.py) and reassembles HELLO and TELEMETRY from theirs.

Filtering: where python-can filters in hardware or in the kernel (socketcan, and most adapters)
the node's acceptance filter goes to `can_filters`; slcan and virtual filter in software, and
python-can's `recv(timeout=0)` returns None at the first frame its software filter rejects, so for
those the link applies the same node test itself and passes no filter.

`counters.tx_bytes`: slcan: the ASCII bytes written to the adapter (6 + 2 * DLC per frame, plus
the 10 bytes python-can writes at open), what the lockstep simulator's `link_rx_total` needs; any
other interface: 16 bytes per frame (one `struct can_frame`).
"""
from __future__ import annotations

import errno
import time

import can

from firmware import can_map as M
from firmware.hal.link import Link, LinkError

WRITE_TIMEOUT_S = 0.05            # a frame the adapter cannot take within this long: link lost
MAX_FRAMES_PER_POLL = 512
SOFTWARE_FILTERED = ("slcan", "virtual")
SLCAN_OPEN_BYTES = 10             # python-can 4.x at open with a bitrate: C\r S6\r \r O\r O\r
SLCAN_FRAME_OVERHEAD = 6          # t III L ... \r
SOCKETCAN_FRAME_BYTES = 16

_REASONS = {
    errno.ENOENT: "no such port (adapter not present or unplugged)",
    errno.ENODEV: "no such CAN interface",
    errno.ENXIO: "no such device (nothing behind the port)",
    errno.EACCES: "permission denied (is the user in the dialout group?)",
    errno.EPERM: "permission denied",
    errno.EBUSY: "busy: another program has the port open",
    errno.ENETDOWN: "CAN interface is down (ip link set can0 up type can bitrate ...)",
    errno.ENOBUFS: "transmit queue full (no other node acknowledges: bus unpowered or bus-off?)",
    errno.EIO: "I/O error (adapter unplugged?)",
}


def _reason(exc: BaseException) -> str:
    """One line for an exception from python-can (looking through its wrapping for an errno)."""
    seen = exc
    for _ in range(5):
        if seen is None:
            break
        code = getattr(seen, "errno", None)
        if code is None and getattr(seen, "error_code", None) is not None:
            code = seen.error_code
        if isinstance(code, int) and code in _REASONS:
            return _REASONS[code]
        seen = seen.__cause__ or seen.__context__
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text


class CanLink(Link):
    """The MCU link over CAN (python-can)."""

    kind = "can"
    IO_ERRORS = (can.CanError, OSError)     # CanOperationError (adapter gone, bus-off, down), serial

    def __init__(self, cfg, clock_ns=time.monotonic_ns) -> None:
        super().__init__(cfg, clock_ns)
        self.interface = cfg.interface
        self.channel = cfg.channel
        self.bitrate = cfg.bitrate
        self.node_id = cfg.node_id
        if not M.NODE_MIN <= self.node_id <= M.NODE_MAX:
            raise LinkError("[link] node_id: %r is not a node id 1..15" % (self.node_id,))
        self.port = str(cfg.channel)
        self._bus: can.BusABC | None = None
        self._slcan = self.interface == "slcan"
        self._own_filter = self.interface in SOFTWARE_FILTERED
        self._fd = -1
        self.assembler = M.Assembler(self.node_id)
        self._asm_errors = 0
        self.error_frames = 0                      # CAN error frames seen (socketcan)
        # one preallocated Message per DLC: _send only fills its bytes
        self._msgs = [can.Message(arbitration_id=0, is_extended_id=False, data=bytearray(n))
                      for n in range(9)]
        self._ids = {t: M.can_id(self.node_id, t) for t in M.CMD_DLC}
        self._frame_bytes = [(SLCAN_FRAME_OVERHEAD + 2 * n) if self._slcan else SOCKETCAN_FRAME_BYTES
                             for n in range(9)]

    @property
    def heartbeat(self) -> M.Heartbeat:
        """The MCU's last HEARTBEAT (state, faults, TEC/REC, bus-off count)."""
        return self.assembler.heartbeat

    @property
    def heartbeat_count(self) -> int:
        return self.assembler.heartbeats

    # ---- hooks ---------------------------------------------------------------------------------

    def _open(self) -> None:
        kwargs = {"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate}
        if not self._own_filter:
            kwargs["can_filters"] = [M.acceptance_filter(self.node_id)]
        if self._slcan:
            # a pty or a CANable-style adapter needs no settling time; timeout=0 makes the serial
            # reads behind recv(timeout=0) non-blocking
            kwargs.update(sleep_after_open=0, timeout=0)
        try:
            bus = can.Bus(**kwargs)
        except can.CanInterfaceNotImplementedError as exc:
            raise LinkError("[link] interface: python-can interface %r not available: %s"
                            % (self.interface, _reason(exc))) from exc
        except (can.CanError, OSError, ValueError) as exc:
            bad = exc if isinstance(exc, ValueError) else exc.__cause__
            if isinstance(bad, ValueError):              # python-can refused a setting
                if "bitrate" in str(bad).lower():
                    raise LinkError("[link] bitrate: %d bit/s: %s (interface %s)"
                                    % (self.bitrate, bad, self.interface)) from exc
                raise LinkError("[link] channel: %r: %s (interface %s)"
                                % (self.channel, bad, self.interface)) from exc
            raise LinkError("%s: %s" % (self.port, _reason(exc))) from exc
        self._bus = bus
        try:
            self._fd = bus.fileno()
        except Exception:
            self._fd = -1
        self.assembler.reset()
        if self._slcan:
            self.counters.tx_bytes += SLCAN_OPEN_BYTES

    def _close(self) -> None:
        bus, self._bus, self._fd = self._bus, None, -1
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:
                return                              # the port is gone: nothing was written
            if self._slcan:
                self.counters.tx_bytes += 2         # python-can closes the channel: C\r

    def _send(self, msg_type: int, seq: int, payload) -> int:
        dlc = M.CMD_DLC[msg_type]
        msg = self._msgs[dlc]
        M._U16.pack_into(msg.data, 0, seq)
        msg.data[2:dlc] = payload
        msg.arbitration_id = self._ids[msg_type]
        self._bus.send(msg, timeout=WRITE_TIMEOUT_S)
        return self._frame_bytes[dlc]

    def _receive(self, handler) -> None:
        bus = self._bus
        asm = self.assembler
        ser = getattr(bus, "serialPortOrig", None) if self._slcan else None
        for _ in range(MAX_FRAMES_PER_POLL):
            try:
                msg = bus.recv(timeout=0)
            except (ValueError, IndexError):
                # slcan: python-can could not parse a line (garbled by line noise or a cut-off
                # record at open); the line is consumed, so count it and go on
                self._rx_error(1)
                continue
            if msg is None:
                # slcan: recv() also returns None after consuming an adapter answer (the `z\r`
                # acknowledging each frame we sent, `\r`, `\a`); frames may still be waiting
                if ser is not None and ser.in_waiting:
                    continue
                break
            if msg.is_error_frame:
                self.error_frames += 1
                if msg.arbitration_id & M.CAN_ERR_BUSOFF:
                    raise can.CanOperationError("CAN controller went bus-off (error frame)")
                continue
            asm.feed(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.data, handler)
        errors = asm.errors
        if errors != self._asm_errors:
            self._rx_error(errors - self._asm_errors)
            self._asm_errors = errors
