"""Intel HEX loader: data (00), end of file (01), extended segment (02) and linear (04) address
records; start-address records (03, 05) are accepted and ignored (GO uses the vector table).
Every record's checksum is verified; errors name the file and the line."""
from __future__ import annotations

from tools.stm32boot.errors import ImageError


def parse(raw: bytes, path: str) -> list[tuple[int, bytes]]:
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise ImageError("%s: not an Intel HEX file (non-ASCII bytes)" % path) from None
    pieces: list[tuple[int, bytes]] = []
    upper = 0  # base from the last 02/04 record
    seen_eof = False
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue

        def bad(why: str) -> ImageError:
            return ImageError("%s line %d: %s" % (path, lineno, why))

        if seen_eof:
            raise bad("data after the end-of-file record")
        if line[0] != ":":
            raise bad("record does not start with ':'")
        try:
            rec = bytes.fromhex(line[1:])
        except ValueError:
            raise bad("not hexadecimal") from None
        if len(rec) < 5 or len(rec) != 5 + rec[0]:
            raise bad("record length does not match its byte count")
        if sum(rec) & 0xFF:
            raise bad("checksum mismatch (record says 0x%02X, computed 0x%02X)"
                      % (rec[-1], (-sum(rec[:-1])) & 0xFF))
        count, offset, rtype, data = rec[0], int.from_bytes(rec[1:3], "big"), rec[3], rec[4:-1]
        if rtype == 0x00:
            pieces.append((upper + offset, data))
        elif rtype == 0x01:
            seen_eof = True
        elif rtype in (0x02, 0x04):
            if count != 2:
                raise bad("address record must hold 2 bytes")
            value = int.from_bytes(data, "big")
            upper = value << 4 if rtype == 0x02 else value << 16
        elif rtype in (0x03, 0x05):
            if count != 4:
                raise bad("start address record must hold 4 bytes")
        else:
            raise bad("unknown record type 0x%02X" % rtype)
    if not seen_eof:
        raise ImageError("%s: no end-of-file record (truncated file?)" % path)
    return pieces
