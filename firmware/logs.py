"""The vehicle program's log: one line per record on stderr; under journald a `<N>` priority prefix
(SyslogLevelPrefix) instead of a level word, since journald stamps the time and unit itself."""
from __future__ import annotations

import logging
import os
import sys

log = logging.getLogger("ains")


class LineFormatter(logging.Formatter):
    PRIO = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
            logging.CRITICAL: 2}

    def __init__(self, journal: bool) -> None:
        super().__init__()
        self.journal = journal

    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage().replace("\n", " ")
        if self.journal:
            return "<%d>%s" % (self.PRIO.get(record.levelno, 6), msg)
        return "%s %s" % (record.levelname.lower(), msg)


def setup_logging(level: int = logging.INFO) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(LineFormatter(bool(os.environ.get("JOURNAL_STREAM"))))
    log.handlers[:] = [handler]
    log.setLevel(level)
    log.propagate = False
