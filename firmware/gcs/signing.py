"""MAVLink 2 signing on a pymavlink connection, with every refused frame counted by reason.

pymavlink's own `check_signature` records a stream's timestamp *before* it compares the signature,
so one forged frame with a far-future timestamp would lock the real ground station out (its honest
timestamps then look like replays), and every forged stream id grows the table. This replacement
checks the signature first and remembers a timestamp only for a correctly signed frame; it also tells
bad signatures from replays, which pymavlink folds into one `badsig_count`.

pymavlink's signing clock also stands still between frames (it grows by one per frame sent); ours
is kept on the wall clock, never behind it, for signing and for the new-stream check, so a new
stream more than 60 s behind the wall clock is refused however long the link was silent.
"""
from __future__ import annotations

import hashlib
import time
from typing import Callable

from .pymav import keep_signing_clock, replace_signature_check

SIGNING_EPOCH = 1420070400          # 2015-01-01T00:00:00Z
NEW_STREAM_SLACK = 60 * 100_000     # a new stream may start up to 60 s (in 10 µs units) behind us
RADIO_STATUS = 109                  # the one message accepted unsigned: radios cannot sign it


def signing_now(wall_clock: Callable[[], float] = time.time) -> int:
    """Signing timestamp (10 µs units since 2015): wall-clock time by the MAVLink spec, on purpose."""
    return int((max(wall_clock(), SIGNING_EPOCH) - SIGNING_EPOCH) * 100_000)


class SignatureGuard:
    """Installed on one connection: outgoing frames signed, incoming ones checked and counted.

    `wall_clock` (seconds since 1970, `time.time` by default) is what the signing clock never falls
    behind; tests pass a fake one to skip a silent minute.
    """

    def __init__(self, conn, key: bytes, link_id: int = 0,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.key = key
        self.good = 0
        self.unsigned = 0      # unsigned frames refused
        self.bad = 0           # signed with another key (or altered)
        self.replay = 0        # correctly signed but the timestamp did not advance
        self._failed = False
        self._mav = conn.mav
        conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=self._allow_unsigned,
                           initial_timestamp=signing_now(wall_clock), link_id=link_id)
        keep_signing_clock(conn, lambda: signing_now(wall_clock))
        replace_signature_check(conn, self._check)

    def _check(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        signing = self._mav.signing
        link_id = msgbuf[-13]
        stamp = int.from_bytes(msgbuf[-12:-6], "little")
        digest = hashlib.sha256(self.key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            self.bad += 1
            self._failed = True
            return False
        stream = (link_id, src_system, src_component)
        last = signing.stream_timestamps.get(stream)
        if (stamp <= last) if last is not None else (stamp + NEW_STREAM_SLACK < signing.timestamp):
            self.replay += 1
            self._failed = True
            return False
        signing.stream_timestamps[stream] = stamp
        signing.timestamp = max(signing.timestamp, stamp)
        self.good += 1
        return True

    def _allow_unsigned(self, mav, msg_id: int) -> bool:
        # pymavlink also asks after a failed signature check; that frame is already counted
        if self._failed:
            self._failed = False
            return False
        if msg_id == RADIO_STATUS:
            return True
        self.unsigned += 1
        return False
