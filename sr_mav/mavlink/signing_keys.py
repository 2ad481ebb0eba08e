"""MAVLink 2 signing keys: the key file (MAVProxy's passphrase format), the secret derived from it, the pipe
that hands a per-flight key to a child of ``sr-mav fly``. No pymavlink here: the launcher makes and passes keys
before it spawns the FC (:mod:`sr_mav.mavlink.signing` signs with them).
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
import time
from pathlib import Path

from sr_mav.errors import UsageError

#: 2015-01-01 00:00:00 UTC, the signing timestamp's epoch, in Unix seconds.
SIGNING_EPOCH_UNIX_S = 1420070400
#: Longest passphrase a key file may hold (MAVProxy takes any length; this only catches a wrong file).
MAX_PASSPHRASE = 256


def signing_timestamp(now_unix_s: float | None = None) -> int:
    """The spec's timestamp: 10 µs units since 2015-01-01 UTC (a fresh stream must not start in the past)."""
    now = time.time() if now_unix_s is None else now_unix_s
    return int((max(now, SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * 100_000)


def passphrase_to_key(passphrase: str) -> bytes:
    """The 32-byte secret of a passphrase, as MAVProxy's signing module derives it."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def new_passphrase() -> str:
    """256 random bits as 64 hex digits: a passphrase MAVProxy's prompt takes as one word."""
    return secrets.token_hex(32)


def check_passphrase(text: str, where: str) -> str:
    """The passphrase of a key file's text (one line, surrounding whitespace dropped), or a UsageError."""
    passphrase = text.strip()
    if not passphrase:
        raise UsageError(f"{where} is empty (write one with 'sr-mav keygen PATH')")
    if len(passphrase) > MAX_PASSPHRASE or not all(33 <= ord(c) <= 126 for c in passphrase):
        raise UsageError(f"{where} is not a key file: expected one line of at most {MAX_PASSPHRASE} printable "
                         f"ASCII characters without spaces (write one with 'sr-mav keygen PATH')")
    return passphrase


def write_key_file(path: str | Path) -> Path:
    """Write a new key file, mode 0600 from its creation on; an existing file is never overwritten."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise UsageError(f"{path} exists; sr-mav never overwrites a key (choose another path)") from None
    except OSError as exc:
        raise UsageError(f"cannot write key file {path}: {exc.strerror}") from None
    with os.fdopen(fd, "w", encoding="ascii") as fh:
        fh.write(new_passphrase() + "\n")
    return path


def load_key_file(path: str | Path) -> bytes:
    """The secret of a key file; missing, unreadable, readable by others or malformed: a UsageError."""
    path = Path(path)
    try:
        # non-blocking: opening a FIFO for reading would otherwise wait for a writer, silently, for ever
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise UsageError(f"cannot read key file {path}: {exc.strerror}") from None
    with os.fdopen(fd, "rb") as fh:
        mode = os.fstat(fh.fileno()).st_mode
        if not stat.S_ISREG(mode):
            raise UsageError(f"key file {path} is not a regular file")
        try:
            data = fh.read(MAX_PASSPHRASE + 64)
        except OSError as exc:
            raise UsageError(f"cannot read key file {path}: {exc.strerror}") from None
    if mode & 0o077:
        raise UsageError(f"key file {path} is readable by others (mode {stat.S_IMODE(mode):04o}); "
                         f"chmod 600 {path}")
    return passphrase_to_key(check_passphrase(_ascii(data, f"key file {path}"), f"key file {path}"))


def load_key_fd(fd: int) -> bytes:
    """The secret handed over on an inherited pipe (``sr-mav fly`` to its children): read to EOF, closed."""
    chunks = []
    try:
        while chunk := os.read(fd, 4096):
            chunks.append(chunk)
        os.close(fd)
    except OSError as exc:
        raise UsageError(f"cannot read the key from file descriptor {fd}: {exc.strerror}") from None
    where = f"the key on file descriptor {fd}"
    return passphrase_to_key(check_passphrase(_ascii(b"".join(chunks), where), where))


def key_pipe(passphrase: str) -> int:
    """A pipe holding ``passphrase`` (write end closed): the read end, for a child's ``pass_fds``.

    The key never appears in a command line or an environment (both readable in /proc by the same user, the
    command line by everyone); only the descriptor's number does.
    """
    read_fd, write_fd = os.pipe()
    try:
        os.write(write_fd, passphrase.encode("ascii") + b"\n")  # far below the pipe's buffer: never blocks
    finally:
        os.close(write_fd)
    return read_fd


def _ascii(data: bytes, where: str) -> str:
    try:
        return data.decode("ascii")
    except UnicodeDecodeError:
        raise UsageError(f"{where} is not a key file: it is not ASCII text") from None
