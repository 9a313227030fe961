"""The pseudo-terminal the print host opens instead of the printer's serial port.

Named ptylink (not pty) so it never shadows the standard library's `pty`.

The slave end is linked at a stable path (config `host.link`). We keep our own slave fd open
for the pty's whole life: a pty master reads EIO whenever no slave fd is open, and OctoPrint
opens and closes the port on connect, so without it the daemon would see spurious hang-ups.
"""
from __future__ import annotations

import grp
import os
import termios
import tty
from dataclasses import dataclass


class LinkError(RuntimeError):
    """The link path cannot be created; the message names config key `host.link`."""


def set_raw(fd: int) -> None:
    """Raw mode, no echo, no CR/LF translation: bytes pass as they are."""
    tty.setraw(fd, termios.TCSANOW)
    attrs = termios.tcgetattr(fd)
    attrs[3] &= ~(termios.ECHO | termios.ECHONL | termios.ICANON)
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


@dataclass
class PtyLink:
    master: int
    keeper: int          # our own slave fd, held open so the master never reads EIO
    slave_path: str      # /dev/pts/N
    link: str | None     # symlink path, or None when not linked

    def close(self) -> None:
        for fd in (self.master, self.keeper):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link and os.path.islink(self.link) and os.readlink(self.link) == self.slave_path:
            try:
                os.unlink(self.link)
            except OSError:
                pass

    def state(self) -> dict:
        return {"slave": self.slave_path, "link": self.link}


def open_pty(link: str | None = None, group: str | None = None, mode: int = 0o660) -> PtyLink:
    """Create a raw pty; optionally symlink its slave at `link` with `mode` and `group`.

    `group` is applied only when it exists on this system and we may change it (a
    non-root test run keeps the caller's group).
    """
    master, slave = os.openpty()
    set_raw(master)
    set_raw(slave)
    os.set_blocking(master, False)
    slave_path = os.ttyname(slave)
    try:
        os.chmod(slave_path, mode)
        if group:
            try:
                os.chown(slave_path, -1, grp.getgrnam(group).gr_gid)
            except (KeyError, PermissionError):
                pass
        if link:
            _make_link(slave_path, link)
    except LinkError:
        os.close(master)
        os.close(slave)
        raise
    return PtyLink(master, slave, slave_path, link)


def _make_link(target: str, link: str) -> None:
    parent = os.path.dirname(os.path.abspath(link))
    try:
        os.makedirs(parent, exist_ok=True)
        if os.path.islink(link) or os.path.exists(link):
            if not os.path.islink(link):
                raise LinkError(f"host.link: {link} exists and is not a symlink; refusing to replace it")
            os.unlink(link)
        os.symlink(target, link)
    except OSError as exc:
        raise LinkError(f"host.link: cannot create {link}: {exc.strerror}") from None
