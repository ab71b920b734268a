"""Who is at the console: a token of each person's own, kept hashed, revocable.

``armcal web grant LOGIN`` makes a token for LOGIN and shows it once; the
tokens file (``web-tokens.json`` beside the database unless ``--tokens``
says otherwise, mode 0600) keeps only its SHA-256, with the login, whether
that login may release a calibration from the page, and when it was granted
and revoked.  A token is 32 random bytes, so a plain SHA-256 of it is as hard
to turn back as the token is to guess; a copy of the file opens nothing.

:class:`GrantBook` answers the console's one question, *whose token is
this?*, and reads the file again whenever it changed (a revoke takes effect
on the next request, with no restart).  The token ``armcal web`` makes at
start belongs to the login running it (the URL it prints; under systemd the
service's own user), which may not release.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import secrets
import stat
import threading
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from calibrate.errors import ConfigError, InputError
from daq.display import shown

TOKENS_FILE = "web-tokens.json"
"""The tokens file's name, beside the database."""
FORMAT = 1
LOGIN_RE = re.compile(r"[a-z_][a-z0-9_.-]{0,31}")
"""A login as the system's: lower-case letters, digits, ``_ . -``, at most 32 characters."""


@dataclass(frozen=True)
class Identity:
    """Who a request is from: the login every web action records, and whether it may release."""

    login: str
    may_release: bool = False


@dataclass(frozen=True)
class Grant:
    """One login's token, as the tokens file keeps it (the token's hash, never the token)."""

    login: str
    token_sha256: str
    may_release: bool
    granted_utc: str
    revoked_utc: str | None = None


def new_token() -> str:
    """A fresh token: 32 random bytes, URL-safe (43 characters)."""
    return secrets.token_urlsafe(32)


def checked_login(login: str) -> str:
    """``login`` when it is a login (:data:`LOGIN_RE`); InputError otherwise."""
    if not LOGIN_RE.fullmatch(login):
        raise InputError(f"login {shown(login, 40)!s} is not a login (a-z, 0-9, _ . -, at most 32, "
                         "starting with a letter or _)")
    return login


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "surrogateescape")).hexdigest()


def tokens_path(db: Path, given: Path | None = None) -> Path:
    """The tokens file: ``given``, else :data:`TOKENS_FILE` beside the database."""
    return given if given is not None else db.parent / TOKENS_FILE


def read_grants(path: Path) -> list[Grant]:
    """Every grant in ``path`` (none when it does not exist).

    Raises
    ------
    ConfigError
        When the file may be read or changed by another user, or is not a tokens file.
    """
    try:
        st = path.stat()
        raw = path.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as err:
        raise ConfigError(f"cannot read the web tokens file {path}: {err.strerror}") from err
    if st.st_mode & 0o077 or not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"the web tokens file {path} may be read by others (mode {st.st_mode & 0o777:o}): "
                          f"chmod 600 {path}")
    try:
        doc = json.loads(raw)
        if doc.get("format") != FORMAT:
            raise ValueError(f"format {doc.get('format')!r} is not {FORMAT}")
        return [Grant(**g) for g in doc["grants"]]
    except (ValueError, TypeError, KeyError, AttributeError) as err:
        raise ConfigError(f"{path} is not a web tokens file: {shown(err, 200)}") from err


def write_grants(path: Path, grants: list[Grant], protect: tuple[Path, ...] = ()) -> None:
    """``grants`` to ``path`` (mode 0600), whole or not at all."""
    from daq.store.files import write_atomic

    text = json.dumps({"format": FORMAT, "grants": [asdict(g) for g in grants]}, indent=1) + "\n"
    write_atomic(path, text, mode=0o600, protect=protect)
    try:
        path.chmod(0o600)
    except OSError as err:
        raise ConfigError(f"cannot make {path} private: {err.strerror}") from err


def grant(path: Path, login: str, may_release: bool, now_utc: str,
          protect: tuple[Path, ...] = ()) -> tuple[str, Grant]:
    """A new token for ``login`` (any token it had before stops working); the token and its grant."""
    checked_login(login)
    token = new_token()
    new = Grant(login, token_hash(token), may_release, now_utc)
    others = [g for g in read_grants(path) if g.login != login or g.revoked_utc is not None]
    write_grants(path, [*others, new], protect)
    return token, new


def revoke(path: Path, login: str, now_utc: str, protect: tuple[Path, ...] = ()) -> Grant:
    """``login``'s token stops working (its grant is kept, marked revoked)."""
    grants = read_grants(path)
    live = [g for g in grants if g.login == login and g.revoked_utc is None]
    if not live:
        raise InputError(f"no token granted to {shown(login, 40)} in {path} (armcal web grants lists them)")
    revoked = replace(live[0], revoked_utc=now_utc)
    write_grants(path, [revoked if g is live[0] else g for g in grants], protect)
    return revoked


class GrantBook:
    """Whose token is this: the start token's owner, or a login of the tokens file (read when it changes).

    Parameters
    ----------
    path : Path
        The tokens file (it need not exist).
    owner : Identity
        Who the start token is (the login running ``armcal web``).
    owner_token : str
        The token made at start.
    """

    def __init__(self, path: Path, owner: Identity, owner_token: str):
        self.path = path
        self.owner = owner
        self._owner_hash = token_hash(owner_token)
        self._lock = threading.Lock()
        self._seen: tuple[int, int, int] | None = None
        self._grants: list[Grant] = []

    def _current(self) -> list[Grant]:
        try:
            st = os.stat(self.path)
            key: tuple[int, int, int] | None = (st.st_ino, st.st_mtime_ns, st.st_size)
        except FileNotFoundError:
            key = None
        with self._lock:
            if key != self._seen:
                self._grants = [g for g in read_grants(self.path) if g.revoked_utc is None] if key else []
                self._seen = key
            return self._grants

    def lookup(self, token: str | None) -> Identity | None:
        """The identity ``token`` stands for, or None (no such token, or revoked)."""
        if not token:
            return None
        h = token_hash(token)
        found = None
        for g in self._current():
            if hmac.compare_digest(h, g.token_sha256):
                found = Identity(g.login, g.may_release)
        if hmac.compare_digest(h, self._owner_hash):
            found = self.owner
        return found
