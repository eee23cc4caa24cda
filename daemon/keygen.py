"""``skynav keygen FILE``: a new 32-byte secret key (Zenoh sample signing, MAVLink 2 signing).

The key is written as 64 hexadecimal characters and a newline (the format every key file of
skynav is read in, :mod:`skynav.secret_keys`), from the operating system's random source
(:func:`secrets.token_bytes`). The file is created 0640, with ``--group`` (the installation uses
``skynav``: the service reads it, members of the group may copy it to the stations that verify
the rover), under a temporary name, flushed and then linked into place, so that a half-written
key is never seen and an existing key is never replaced by accident: that needs ``--force``,
since every consumer holding the old key then rejects the rover's samples.
"""

from __future__ import annotations

import argparse
import contextlib
import grp
import os
import secrets
import sys
from pathlib import Path

from . import exit_codes
from .secret_keys import KEY_BYTES

KEY_MODE = 0o640


class KeygenError(RuntimeError):
    """The key cannot be written (one line naming the file and the reason)."""


def write_key(path: Path, group: str | None = None, force: bool = False) -> Path:
    """Write a new random key to ``path`` (mode 0640, group ``group`` if given); raises
    :class:`KeygenError` when it exists (unless ``force``), the group is unknown or the folder
    cannot be written."""
    gid = -1
    if group is not None:
        try:
            gid = grp.getgrnam(group).gr_gid
        except KeyError:
            raise KeygenError(f"group {group!r} does not exist (create it first: "
                              "systemd-sysusers, docs/install.md)") from None
    if path.exists() or path.is_symlink():
        if not force:
            raise KeygenError(f"{os.fspath(path)!r} exists: keep it, or replace it with --force "
                              "(every consumer then needs the new key)")
        if path.is_symlink() or not path.is_file():
            raise KeygenError(f"{os.fspath(path)!r} is not a regular file; not replaced")
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    text = (secrets.token_bytes(KEY_BYTES).hex() + "\n").encode("ascii")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, KEY_MODE)
    except OSError as exc:
        raise KeygenError(f"cannot write in {os.fspath(path.parent)!r}: {exc.strerror}") from None
    try:
        try:
            os.fchmod(fd, KEY_MODE)  # whatever the umask
            if gid != -1:
                os.fchown(fd, -1, gid)
            os.write(fd, text)
            os.fsync(fd)
        finally:
            os.close(fd)
        if force:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)  # fails if the name appeared meanwhile: never overwrites
    except OSError as exc:
        raise KeygenError(f"cannot write {os.fspath(path)!r}: {exc.strerror}") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def add_subcommand(sub: argparse._SubParsersAction) -> None:
    """Register ``skynav keygen`` on the command line's subparsers."""
    p = sub.add_parser("keygen", help="write a new 32-byte signing key (Zenoh or MAVLink)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("file", help="the key file to create, e.g. /etc/skynav/zenoh.key")
    p.add_argument("--group", default=None,
                   help="group of the file (the installation uses skynav); default: yours")
    p.add_argument("--force", action="store_true", help="replace an existing key")
    p.set_defaults(func=_command)


def _command(args: argparse.Namespace) -> int:
    try:
        path = write_key(Path(args.file), args.group, args.force)
    except KeygenError as exc:
        print(f"skynav keygen: {exc}", file=sys.stderr)
        return exit_codes.CONFIG_ERROR
    print(f"wrote a new key to {os.fspath(path)} (mode 0640); set zenoh.signing_key (and give "
          "the key to the stations that verify this rover)")
    return exit_codes.OK
