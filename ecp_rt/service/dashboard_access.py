"""Who may move the rig from the dashboard: a token for every command, the Origin checked.

Viewing (the page, the status, the live stream, the experiments' list and downloads) needs no
token. Every command (start, stop, e-stop, clear, set, reference, controller) does: a random token
made when the service starts, sent in the ``X-ECP-Token`` header. It is written to a file that only
the service's user and the control socket's group can read (mode 0640, beside the control socket)
and printed once, as a URL, in the service's log, the way Jupyter does. So the dashboard opens no
wider door than the socket: whoever can read the token file could use the socket anyway.

Browsers send an ``Origin`` header with every POST and every WebSocket handshake. A request whose
``Origin`` is not the dashboard's own is refused, so a page from elsewhere cannot drive the rig
through a lab member's browser (and cannot read the live stream either).
"""

from __future__ import annotations

import hmac
import os
import secrets
from pathlib import Path
from urllib.parse import urlsplit

from ecp_rt.errors import OutputError

__all__ = ["TOKEN_HEADER", "AccessToken", "same_origin"]

TOKEN_HEADER = "X-ECP-Token"


class AccessToken:
    """The dashboard's command token: :meth:`write` it to its file, :meth:`accepts` a request's."""

    def __init__(self, value: str | None = None) -> None:
        self.value = value if value is not None else secrets.token_urlsafe(32)

    def accepts(self, presented: str | None) -> bool:
        """True if ``presented`` is the token (compared in constant time)."""
        return presented is not None and hmac.compare_digest(presented, self.value)

    def write(self, path: Path, gid: int | None = None) -> None:
        """Write the token to ``path``, mode 0640 (group ``gid`` if given), replacing any old
        file; an :class:`OutputError` if it cannot be written."""
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                if gid is not None:
                    os.fchown(fd, -1, gid)
                os.fchmod(fd, 0o640)
                os.write(fd, (self.value + "\n").encode())
            finally:
                os.close(fd)
            os.replace(tmp, path)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise OutputError(
                f"cannot write the dashboard's token file {path}: {e.strerror or e}"
            ) from None


def same_origin(origin: str | None, host: str | None, scheme: str = "http") -> bool:
    """True if a request's ``Origin`` header is the dashboard's own (``scheme://host``), or absent
    (not a browser: the token alone decides)."""
    if origin is None:
        return True
    if host is None:
        return False
    parts = urlsplit(origin)
    return parts.scheme == scheme and parts.netloc.lower() == host.lower() and not parts.path
