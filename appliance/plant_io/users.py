# The OPC UA users file: names and scrypt password hashes, read strictly, written atomically.
"""Users file: one user a line, `name:scrypt:N:r:p:salt:hash` (salt and hash base64), `#` comments and
blank lines allowed. Only hashes are stored. The file is written owner-only (0600) and replaced atomically, so
a killed write leaves the old file.

Checking a password costs one scrypt (about 0.1 s and 16 MiB at the default N = 2**14, r = 8): hashlib runs
it without the GIL, so the OPC UA server's thread does it without stalling the daemon's loop. An unknown name
costs the same as a wrong password, so a client cannot tell which names exist.

    python -m appliance.plant_io.users FILE NAME     set NAME's password (asked twice, or one line on stdin)
    python -m appliance.plant_io.users FILE --remove NAME
"""

from __future__ import annotations

import argparse
import base64
import binascii
import getpass
import hashlib
import hmac
import os
import re
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path

from appliance.config.schema import read_text_file
from appliance.errors import ApplianceError
from firmware_io.runtime.atomic import atomic_write

SCHEME = "scrypt"
DEFAULT_N = 2**14
DEFAULT_R = 8
DEFAULT_P = 1
SALT_BYTES = 16
HASH_BYTES = 32
N_RANGE = (2**10, 2**20)  # powers of two; beyond 2**20 one check would take seconds and a GiB
R_RANGE = (1, 32)
P_RANGE = (1, 16)
MAX_FILE_BYTES = 1_000_000
MIN_PASSWORD_CHARS = 8
FILE_MODE = 0o600
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}")


class UsersFileError(ApplianceError):
    """The users file is missing, unreadable or malformed; the message names the file and the line."""


@dataclass(frozen=True)
class PasswordHash:
    n: int
    r: int
    p: int
    salt: bytes
    digest: bytes

    def encode(self) -> str:
        b64 = base64.b64encode
        return f"{SCHEME}:{self.n}:{self.r}:{self.p}:{b64(self.salt).decode()}:{b64(self.digest).decode()}"

    @classmethod
    def decode(cls, text: str) -> PasswordHash:
        """A hash from its `scrypt:N:r:p:salt:hash` text; ValueError saying which field is wrong."""
        fields = text.split(":")
        if len(fields) != 6 or fields[0] != SCHEME:
            raise ValueError(f"expected {SCHEME}:N:r:p:salt:hash")
        try:
            n, r, p = (int(f) for f in fields[1:4])
        except ValueError:
            raise ValueError("N, r and p must be integers") from None
        _check_cost(n, r, p)
        try:
            salt = base64.b64decode(fields[4], validate=True)
            digest = base64.b64decode(fields[5], validate=True)
        except binascii.Error:
            raise ValueError("salt and hash must be base64") from None
        if len(salt) < 8 or not 16 <= len(digest) <= 64:
            raise ValueError("salt must have at least 8 bytes and the hash 16 to 64")
        return cls(n, r, p, salt, digest)

    def derive(self, password: str) -> bytes:
        return _scrypt(password, self.salt, self.n, self.r, self.p, len(self.digest))

    def matches(self, password: str) -> bool:
        return hmac.compare_digest(self.derive(password), self.digest)


def _check_cost(n: int, r: int, p: int) -> None:
    if not (N_RANGE[0] <= n <= N_RANGE[1] and n & (n - 1) == 0):
        raise ValueError(f"N must be a power of two in {N_RANGE[0]}..{N_RANGE[1]}, got {n}")
    if not (R_RANGE[0] <= r <= R_RANGE[1]) or not (P_RANGE[0] <= p <= P_RANGE[1]):
        raise ValueError(f"r must be in {R_RANGE[0]}..{R_RANGE[1]} and p in {P_RANGE[0]}..{P_RANGE[1]}, "
                         f"got r={r}, p={p}")


def _scrypt(password: str, salt: bytes, n: int, r: int, p: int, dklen: int) -> bytes:
    return hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, dklen=dklen,
                          maxmem=2 * 128 * r * n + 1024 * 1024)


def hash_password(password: str, *, n: int = DEFAULT_N, r: int = DEFAULT_R, p: int = DEFAULT_P,
                  salt: bytes | None = None) -> PasswordHash:
    _check_cost(n, r, p)
    salt = secrets.token_bytes(SALT_BYTES) if salt is None else salt
    return PasswordHash(n, r, p, salt, _scrypt(password, salt, n, r, p, HASH_BYTES))


class UserStore:
    """The users of one file, by name."""

    def __init__(self, users: dict[str, PasswordHash], path: Path | None = None) -> None:
        self.users = dict(users)
        self.path = path
        # An unknown name is checked against this, so it costs what a known one does.
        self._decoy = PasswordHash(DEFAULT_N, DEFAULT_R, DEFAULT_P, b"\0" * SALT_BYTES, b"\1" * HASH_BYTES)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.users)

    def verify(self, name: str, password: str) -> bool:
        h = self.users.get(name)
        ok = (h or self._decoy).matches(password)
        return ok and h is not None

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> UserStore:
        p = Path(path)
        text = read_text_file(p, max_bytes=MAX_FILE_BYTES, what="users file", error=UsersFileError)
        return cls(parse(text, str(p)), p)


def parse(text: str, where: str) -> dict[str, PasswordHash]:
    users: dict[str, PasswordHash] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, record = line.partition(":")
        if not sep or not NAME_PATTERN.fullmatch(name):
            raise UsersFileError(f"{where}:{number}: expected name:{SCHEME}:N:r:p:salt:hash with a name of "
                                 "letters, digits and _.@- (starting with a letter or digit)")
        if name in users:
            raise UsersFileError(f"{where}:{number}: user {name!r} appears twice")
        try:
            users[name] = PasswordHash.decode(record)
        except ValueError as exc:
            raise UsersFileError(f"{where}:{number}: user {name!r}: {exc}") from None
    return users


def _write(path: Path, users: dict[str, PasswordHash]) -> None:
    body = "".join(f"{name}:{h.encode()}\n" for name, h in users.items())
    data = ("# OPC UA users: name:scrypt:N:r:p:salt:hash (python -m appliance.plant_io.users)\n"
            + body).encode()

    def write(fh) -> None:  # type: ignore[no-untyped-def]
        os.fchmod(fh.fileno(), FILE_MODE)  # before the hashes are in it
        fh.write(data)

    atomic_write(path, write)


def set_password(path: str | os.PathLike[str], name: str, password: str) -> None:
    """Add `name` or change its password, keeping the other users; the file is created when missing."""
    p = Path(path)
    if not NAME_PATTERN.fullmatch(name):
        raise UsersFileError(f"{p}: user name {name!r} must be letters, digits and _.@- "
                             "(starting with a letter or digit, at most 64)")
    if len(password) < MIN_PASSWORD_CHARS:
        raise UsersFileError(f"{p}: the password of {name!r} must have at least {MIN_PASSWORD_CHARS} "
                             "characters")
    users = UserStore.load(p).users if p.exists() else {}
    users[name] = hash_password(password)
    _write(p, users)


def remove_user(path: str | os.PathLike[str], name: str) -> None:
    store = UserStore.load(path)
    if name not in store.users:
        raise UsersFileError(f"{path}: no user {name!r} (users: {', '.join(store.names) or 'none'})")
    del store.users[name]
    _write(Path(path), store.users)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m appliance.plant_io.users",
                                 description="Set or remove an OPC UA user's password in a users file.")
    ap.add_argument("file", type=Path)
    ap.add_argument("name")
    ap.add_argument("--remove", action="store_true", help="remove the user instead")
    args = ap.parse_args(argv)
    try:
        if args.remove:
            remove_user(args.file, args.name)
        else:
            if sys.stdin.isatty():
                password = getpass.getpass(f"password for {args.name}: ")
                if getpass.getpass("again: ") != password:
                    print("error: the passwords differ", file=sys.stderr)
                    return 2
            else:
                password = sys.stdin.readline().rstrip("\n")
            set_password(args.file, args.name, password)
    except UsersFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
