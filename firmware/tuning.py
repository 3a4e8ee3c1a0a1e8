"""Live tuning: validate a change exactly as the next start would, persist it atomically, hand it on.

Both the ground-station link (firmware/gcs/params.py, PARAM_SET) and the browser console
(firmware/console/) change the configuration through a `Tuner`: the overlay file with the new values
is written to a temp file and loaded with `firmware.config.load_config`; what the loader refuses is
refused with its one-line message, what it accepts is renamed over the overlay (atomic) and the
caller hands the new Config to `commands.retune`. So a value that is live is one the next boot
accepts, and two writers cannot undo each other: each change re-reads the file under one lock,
and every Tuner of one overlay reports the newest accepted configuration (`Tuner.cfg`).
"""
from __future__ import annotations

import dataclasses
import os
import tempfile
import threading
from pathlib import Path
from typing import Any, Mapping

from firmware.config import Config, ConfigError, load_config
from firmware.overlay import set_keys

_LOCK = threading.Lock()        # one writer of the overlay at a time (GCS thread, console thread)
_NEWEST: dict = {}              # overlay path -> the newest Config accepted into it, by any Tuner


class TuningError(Exception):
    """The tuning target cannot be used (started from files that leave no overlay to write)."""


def get_key(cfg: Config, dotted: str) -> Any:
    """The value of a dotted key (`vision.colors.yellow.h`) in a Config."""
    node: Any = cfg
    for part in dotted.split("."):
        node = node[part] if isinstance(node, dict) else getattr(node, part)
    return node


class Tuner:
    """Validated, persisted changes to one configuration. `param_file` None: the overlay the
    vehicle was started with (load_config(path, overlay)), or live-only when there is none."""

    def __init__(self, cfg: Config, param_file: str | Path | None) -> None:
        self._cfg = cfg
        if not param_file and len(cfg.sources) == 3:
            param_file = cfg.sources[2]      # load_config(path, overlay): the last one is the overlay
        self.param_file = Path(param_file) if param_file else None
        self._key = str(self.param_file.resolve()) if self.param_file else id(self)
        extras = [s for s in cfg.sources[1:]
                  if self.param_file is None or Path(s).resolve() != self.param_file.resolve()]
        if len(extras) > 1:
            raise TuningError(f"param_file {str(self.param_file)!r}: the vehicle was started with "
                              f"{extras[0]!r} and overlay {extras[1]!r}; param_file must be the "
                              f"overlay (or empty)")
        self.base = extras[0] if extras else None
        self.text = self._read()

    @property
    def cfg(self) -> Config:
        """The live configuration: the newest any Tuner of this overlay accepted (the GCS's or
        the console's), so each reports what the other changed."""
        return _NEWEST.get(self._key, self._cfg)

    @property
    def persistent(self) -> bool:
        return self.param_file is not None

    def _read(self) -> str:
        if self.param_file is None or not self.param_file.exists():
            return getattr(self, "text", "")
        try:
            return self.param_file.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise TuningError(f"param_file {str(self.param_file)!r}: cannot read: {exc}") from None

    def set(self, changes: Mapping[str, Any]) -> tuple[bool, str, Config]:
        """Validate and persist dotted-key changes: (accepted, the loader's reason, the new Config)."""
        with _LOCK:
            try:
                base_text = self._read()           # another writer may have saved since
            except TuningError as exc:
                return False, str(exc), self.cfg
            text = set_keys(base_text, changes)
            ok, reason, cfg = self._check_and_save(text)
            if ok:
                self._cfg, self.text = cfg, text
                _NEWEST[self._key] = cfg
            return ok, reason, cfg

    def _check_and_save(self, text: str) -> tuple[bool, str, Config]:
        where = self.param_file.parent if self.param_file else Path(tempfile.gettempdir())
        tmp = ""
        try:
            fd, tmp = tempfile.mkstemp(prefix=".ains-tuning.", suffix=".toml", dir=where)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            try:
                cfg = load_config(self.base, tmp)
            except ConfigError as exc:
                return False, str(exc).replace(tmp + ": ", ""), self.cfg
            if self.param_file is not None:
                os.replace(tmp, self.param_file)   # the validated file itself becomes the overlay
                cfg = dataclasses.replace(cfg, sources=tuple(
                    str(self.param_file) if s == tmp else s for s in cfg.sources))
            return True, "", cfg
        except OSError as exc:
            return False, f"not saved to {str(self.param_file or where)!r}: {exc.strerror}", self.cfg
        finally:
            if tmp and os.path.exists(tmp):
                os.unlink(tmp)
