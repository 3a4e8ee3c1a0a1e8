"""Logins: the password check, sessions that expire, and the bad-password rate limit.

Pure logic on an injected clock (seconds, monotonic), so the rules are tested without waiting.
"""
from __future__ import annotations

import hmac
import secrets
from typing import Callable

COOKIE = "ains_session"


class Sessions:
    """Session tokens (random, 256 bit) with an absolute expiry `session_s` after login."""

    def __init__(self, session_s: float, clock: Callable[[], float]) -> None:
        self.session_s = session_s
        self._clock = clock
        self._expiry: dict[str, float] = {}

    def create(self) -> str:
        now = self._clock()
        self._expiry = {t: e for t, e in self._expiry.items() if e > now}    # forget the expired
        token = secrets.token_urlsafe(32)
        self._expiry[token] = now + self.session_s
        return token

    def valid(self, token: str | None) -> bool:
        if not token:
            return False
        expiry = self._expiry.get(token)
        if expiry is None:
            return False
        if self._clock() >= expiry:
            del self._expiry[token]
            return False
        return True

    def end(self, token: str | None) -> None:
        self._expiry.pop(token or "", None)


class LoginLimiter:
    """After `bad_logins` wrong passwords from one address, refuse every login from it (even a
    right one) for `lockout_s`; a right password before that resets its count."""

    def __init__(self, bad_logins: int, lockout_s: float, clock: Callable[[], float]) -> None:
        self.bad_logins = bad_logins
        self.lockout_s = lockout_s
        self._clock = clock
        self._fails: dict[str, int] = {}
        self._locked_until: dict[str, float] = {}

    def locked_for(self, addr: str) -> float:
        """Seconds this address must still wait (0: it may try)."""
        left = self._locked_until.get(addr, 0.0) - self._clock()
        if left <= 0 and addr in self._locked_until:
            del self._locked_until[addr]
            self._fails.pop(addr, None)
        return max(0.0, left)

    def failed(self, addr: str) -> None:
        n = self._fails.get(addr, 0) + 1
        self._fails[addr] = n
        if n >= self.bad_logins:
            self._locked_until[addr] = self._clock() + self.lockout_s

    def succeeded(self, addr: str) -> None:
        self._fails.pop(addr, None)


def password_ok(given: str, expected: str) -> bool:
    """Constant-time comparison; an empty configured password never matches."""
    return bool(expected) and hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


def origin_ok(origin: str | None, scheme: str, host: str) -> bool:
    """A browser request from our own page: its Origin is this server's scheme://host[:port]."""
    return origin is not None and origin == f"{scheme}://{host}"
