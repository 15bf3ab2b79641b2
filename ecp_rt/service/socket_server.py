"""The server side of the service's local control interface: a Unix socket, one JSON request and
one JSON reply per line (protocol version 1).

One daemon thread ("ecp-rt-ctl") runs a ``selectors`` loop over non-blocking sockets; nothing in
it blocks, so a slow, silent, flooding or vanished client costs the others (and the control loop,
which never waits on this thread) nothing. Each valid request goes to a handler on this thread;
the handler answers at once, refuses with :class:`RequestRefused`, or returns a poll function for
a reply that comes later (``wait``). Replies to one client go out in its request order.

The wire format (one JSON object per line) is :mod:`ecp_rt.service.wire`'s, shared with the
client. Errors this module produces itself: ``bad_json``, ``bad_request``, ``bad_version``,
``line_too_long`` (the connection is then closed), ``busy`` (too many clients; closed) and
``internal`` (the handler raised or returned something that is not a reply). Blank lines are
ignored; an unterminated line at end of input is discarded, never run.
"""

from __future__ import annotations

import contextlib
import errno
import grp
import math
import os
import pathlib
import select
import selectors
import socket
import stat
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, TypeAlias

from ecp_rt.errors import EcpRtError
from ecp_rt.runtime.rt import lower_thread_priority
from ecp_rt.service.wire import (
    MAX_LINE_BYTES,
    BadRequest,
    RequestRefused,
    encode,
    error_reply,
    ok_reply,
    parse_request,
)

Reply: TypeAlias = dict[str, Any]
Poll: TypeAlias = Callable[[], Reply | None]
Handler: TypeAlias = Callable[[str, dict[str, Any]], Reply | Poll]

POLL_INTERVAL_S = 0.020  # how often a pending poll function is called
_LINGER_S = 2.0  # a client being closed gets this long to take its last reply
_REFUSED_LINGER_S = 0.5  # the same for a client refused as one too many
_MAX_REFUSED_LINGERING = 32  # refused clients lingering at once; more are closed at once
_RECV_BYTES = 65536
_MAX_QUEUED_INPUT = 4 * MAX_LINE_BYTES  # complete lines held per client before it is not read
_LINES_PER_TURN = 64  # requests of one client served before the others get a turn
_ACCEPTS_PER_TURN = 64
_ACCEPT_PAUSE_S = 0.1  # after accept() fails (out of file descriptors): retry this much later
_JOIN_TIMEOUT_S = 5.0
_MAX_AF_UNIX_PATH = 107


class SocketInUse(EcpRtError):
    """The control socket's path is taken: another server answers on it, or it is no socket."""


def _peer_gone(sock: socket.socket) -> bool:
    """Whether the peer closed its end entirely (not just its writing half, as ``socat`` does
    after its input ends): then nobody can read a reply any more."""
    poller = select.poll()
    poller.register(sock.fileno(), select.POLLOUT)
    return any(ev & (select.POLLHUP | select.POLLERR) for _, ev in poller.poll(0))


class _Client:
    """One connection's state, touched only by the server thread."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.inbuf = bytearray()  # the line being received
        self.scanned = 0  # how much of inbuf holds no newline
        self.lines: deque[bytes | None] = deque()  # complete lines to serve; None: too long
        self.queued_bytes = 0
        self.out = bytearray()  # reply bytes the kernel has not taken yet
        self.poll: Poll | None = None  # a reply to come, for request poll_id
        self.poll_id: Any = None
        self.poll_cmd = ""
        self.poll_due = 0.0
        self.eof = False  # the peer sent all it will send
        self.closing = False  # no more requests: close once the output is gone (or at deadline)
        self.shut = False  # our writing half is shut: read and discard until EOF or deadline
        self.deadline = math.inf
        self.events = 0  # what the selector watches for it now (0: not registered)
        self.closed = False


class _Wake:
    """Marker for the wake-up socket in the selector."""


class _Listener:
    """Marker for the listening socket in the selector."""


class ControlServer:
    """The control socket's server: bind with :meth:`start` (or ``with``), stop with
    :meth:`close`. ``handler(cmd, args)`` runs on the server's thread for each valid request and
    must not block (see the module's docstring for what it may return or raise)."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        handler: Handler,
        *,
        mode: int = 0o660,
        max_clients: int = 128,
        max_pending_reply_bytes: int = 1 << 20,
        group: str | None = None,
        on_error: Callable[[str], None] | None = None,
    ) -> None:
        if max_clients < 1:
            raise ValueError(f"max_clients must be at least 1, got {max_clients}")
        if max_pending_reply_bytes < 1:
            raise ValueError(
                f"max_pending_reply_bytes must be positive, got {max_pending_reply_bytes}"
            )
        self.path = pathlib.Path(path)
        self._handler = handler
        self._mode = mode
        self._max_clients = max_clients
        self._max_pending = max_pending_reply_bytes
        self._group = group
        self._on_error = on_error
        self._stats = dict.fromkeys(
            ("requests", "replies", "errors", "clients_dropped", "clients_refused"), 0
        )
        self._clients: dict[int, _Client] = {}  # served clients, by file descriptor
        self._refused: set[_Client] = set()  # refused ones, lingering until closed
        self._runnable: set[_Client] = set()  # clients with lines to serve and nothing pending
        self._polling: set[_Client] = set()
        self._closing: set[_Client] = set()
        self._lock = threading.Lock()
        self._started = False
        self._closed = False
        self._stop = False
        self._thread: threading.Thread | None = None
        self._sel: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._inode: tuple[int, int] | None = None  # (st_dev, st_ino) of the socket file we bound
        self._accept_resume = math.inf  # when accepting is paused: when to resume

    # --- the caller's side -------------------------------------------------------------------

    @property
    def clients(self) -> int:
        """Clients connected now."""
        return len(self._clients)

    @property
    def stats(self) -> dict[str, int]:
        """Counts so far: requests (lines received), replies (sent or queued; errors included),
        errors (error replies), clients_dropped (closed for not reading their replies),
        clients_refused (over max_clients)."""
        return dict(self._stats)

    def start(self) -> None:
        """Bind and listen on ``path`` (its parent made 0o770 if missing), with ``mode`` (and
        ``group``), and serve on a daemon thread. Raises RuntimeError if a live server already
        answers on ``path`` or it is not a socket, OSError if it cannot be bound."""
        with self._lock:
            if self._started:
                raise RuntimeError(f"the control server on {self.path} was already started")
            self._started = True
        path = self.path
        if len(os.fsencode(path)) > _MAX_AF_UNIX_PATH:
            raise OSError(
                errno.ENAMETOOLONG,
                f"the control socket path {path} is longer than {_MAX_AF_UNIX_PATH} bytes, the "
                "limit of Unix sockets; choose a shorter path",
            )
        gid = self.gid()
        self._make_parent(gid)
        self._remove_stale()
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            try:
                listener.bind(os.fspath(path))
            except OSError as e:
                raise OSError(
                    e.errno, f"cannot bind the control socket {path}: {e.strerror}"
                ) from e
            st = os.stat(path)
            self._inode = (st.st_dev, st.st_ino)
            os.chmod(path, self._mode)
            if gid is not None:
                os.chown(path, -1, gid)
            listener.listen(socket.SOMAXCONN)
            listener.setblocking(False)
            self._wake_r, self._wake_w = socket.socketpair()
            self._wake_r.setblocking(False)
            self._wake_w.setblocking(False)
            self._sel = selectors.DefaultSelector()
            self._sel.register(listener, selectors.EVENT_READ, _Listener)
            self._sel.register(self._wake_r, selectors.EVENT_READ, _Wake)
        except BaseException:
            listener.close()
            self._unlink_if_ours()
            self._close_wake()
            if self._sel is not None:
                self._sel.close()
            raise
        self._listener = listener
        self._thread = threading.Thread(target=self._run, name="ecp-rt-ctl", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop serving: end the thread (joined), close every client and unlink the socket file
        if it is still the one this server bound. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        thread = self._thread
        if thread is not None:
            self._stop = True
            self._wake()
            if thread is not threading.current_thread():
                thread.join(_JOIN_TIMEOUT_S)
                if thread.is_alive():
                    self._report(
                        f"the control server thread did not stop within {_JOIN_TIMEOUT_S:g} s; "
                        "a request handler is blocking"
                    )
        self._unlink_if_ours()

    def __enter__(self) -> ControlServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def gid(self) -> int | None:
        """The socket's group id (None: the service's own); an OSError for an unknown group."""
        if self._group is None:
            return None
        if self._group.isdigit():
            return int(self._group)
        try:
            return grp.getgrnam(self._group).gr_gid
        except KeyError:
            raise OSError(
                errno.EINVAL,
                f"there is no group {self._group!r} for the control socket {self.path}; create it "
                "or name an existing group",
            ) from None

    def _make_parent(self, gid: int | None) -> None:
        parent = self.path.parent
        if parent.is_dir():
            return
        try:
            parent.mkdir(mode=0o770, parents=True)
        except FileExistsError:
            return
        except OSError as e:
            raise OSError(
                e.errno,
                f"cannot create the control socket's directory {parent}: {e.strerror}; create it "
                "(as the service's installation does) or choose another path",
            ) from e
        os.chmod(parent, 0o770)  # mkdir's mode is masked by the umask
        if gid is not None:
            os.chown(parent, -1, gid)

    def _remove_stale(self) -> None:
        """Remove a socket file nobody answers on; refuse a live one or a file of another kind."""
        path = self.path
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise SocketInUse(
                f"{path} exists and is not a socket; remove it or choose another path for the "
                "control socket"
            )
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(os.fspath(path))
        except (ConnectionRefusedError, FileNotFoundError):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)  # stale: left by a server that is gone
            return
        except (TimeoutError, BlockingIOError):
            pass  # its backlog is full: alive
        except OSError as e:
            raise SocketInUse(f"cannot tell whether a server answers on {path}: {e}") from e
        finally:
            probe.close()
        raise SocketInUse(
            f"another server already answers on {path}; stop it first or choose another control "
            "socket path"
        )

    def _unlink_if_ours(self) -> None:
        if self._inode is None:
            return
        with contextlib.suppress(OSError):
            st = os.lstat(self.path)
            if (st.st_dev, st.st_ino) == self._inode:
                os.unlink(self.path)
        self._inode = None

    def _wake(self) -> None:
        if self._wake_w is not None:
            with contextlib.suppress(OSError):  # full: a wake-up is pending anyway
                self._wake_w.send(b"x")

    def _close_wake(self) -> None:
        for sock in (self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()

    def _report(self, message: str) -> None:
        if self._on_error is not None:
            with contextlib.suppress(Exception):
                self._on_error(message)

    # --- the server thread -------------------------------------------------------------------

    def _run(self) -> None:
        assert self._sel is not None and self._listener is not None
        lower_thread_priority()  # the loop's process comes first
        try:
            while not self._stop:
                try:
                    self._turn(self._sel)
                except Exception as e:  # a bug here must not end the service's control socket
                    self._report(f"control server: {type(e).__name__}: {e}")
                    time.sleep(POLL_INTERVAL_S)
        finally:
            for client in [*self._clients.values(), *self._refused]:
                self._close_client(client)
            self._sel.close()
            self._listener.close()
            self._close_wake()

    def _turn(self, sel: selectors.BaseSelector) -> None:
        for key, mask in sel.select(self._timeout()):
            if key.data is _Listener:
                self._accept()
            elif key.data is _Wake:
                with contextlib.suppress(OSError):
                    while self._wake_r is not None and self._wake_r.recv(4096):
                        pass
            else:
                self._guarded(key.data, mask)
        for client in list(self._runnable):
            self._guarded(client, 0)
        now = time.monotonic()
        for client in list(self._polling):
            if client.poll_due <= now:
                self._guarded(client, 0, poll=True)
        for client in list(self._closing):
            if client.deadline <= now and not client.closed:
                self._close_client(client)
        if self._accept_resume <= now and self._listener is not None:
            self._accept_resume = math.inf
            sel.register(self._listener, selectors.EVENT_READ, _Listener)

    def _timeout(self) -> float | None:
        if self._runnable:
            return 0.0
        due = min(
            (
                min((c.poll_due for c in self._polling), default=math.inf),
                min((c.deadline for c in self._closing), default=math.inf),
                self._accept_resume,
            )
        )
        return None if due == math.inf else max(0.0, due - time.monotonic())

    def _guarded(self, client: _Client, mask: int, *, poll: bool = False) -> None:
        """One client's events, so that nothing it causes reaches the others."""
        if client.closed:
            return
        try:
            if mask & selectors.EVENT_READ:
                self._read(client)
            if poll and not client.closed:
                self._poll(client)
            if not client.closed:
                self._serve(client)
            if not client.closed:
                self._flush(client)
        except Exception as e:
            self._report(f"control server: client closed after {type(e).__name__}: {e}")
            self._close_client(client)

    def _accept(self) -> None:
        assert self._listener is not None and self._sel is not None
        for _ in range(_ACCEPTS_PER_TURN):
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # out of file descriptors, most likely: try again soon
                self._report(f"control server: cannot accept a client: {e}")
                self._sel.unregister(self._listener)
                self._accept_resume = time.monotonic() + _ACCEPT_PAUSE_S
                return
            sock.setblocking(False)
            client = _Client(sock)
            if len(self._clients) >= self._max_clients:
                self._refuse(client)
                continue
            self._clients[sock.fileno()] = client
            self._watch(client)

    def _refuse(self, client: _Client) -> None:
        """Answer ``busy`` and close. Up to a few refused clients linger briefly, reading and
        discarding what they send, so that their writes do not fail before they read why."""
        self._stats["clients_refused"] += 1
        reply = error_reply(
            None,
            "busy",
            f"the control server already has {self._max_clients} clients; try again when one "
            "has disconnected",
        )
        self._send(client, reply)
        if len(self._refused) >= _MAX_REFUSED_LINGERING:
            with contextlib.suppress(OSError):
                client.sock.send(client.out)
            client.closed = True
            client.sock.close()
            return
        self._refused.add(client)
        self._begin_closing(client, _REFUSED_LINGER_S)
        self._flush(client)

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(_RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # reset by the peer
            self._close_client(client)
            return
        if not data:
            client.eof = True
            client.inbuf.clear()  # an unterminated line is never run
            if client.shut or (client.closing and not client.out) or _peer_gone(client.sock):
                self._close_client(client)
            return
        if client.closing:
            return  # discarded: it is being closed
        buf = client.inbuf
        buf += data
        start = 0
        while (nl := buf.find(b"\n", client.scanned)) >= 0:
            line = bytes(buf[start:nl])
            start = client.scanned = nl + 1
            if len(line) > MAX_LINE_BYTES:
                self._too_long(client)
                return
            if line.strip():
                client.lines.append(line)
                client.queued_bytes += len(line)
        del buf[:start]
        client.scanned = len(buf)
        if len(buf) > MAX_LINE_BYTES:
            self._too_long(client)
        elif client.lines and client.poll is None:
            self._runnable.add(client)

    def _too_long(self, client: _Client) -> None:
        """Queue the line_too_long reply behind what came before it; read nothing more."""
        client.inbuf.clear()
        client.scanned = 0
        client.lines.append(None)
        if client.poll is None:
            self._runnable.add(client)
        self._begin_closing(client)

    def _begin_closing(self, client: _Client, linger_s: float = _LINGER_S) -> None:
        client.closing = True
        client.deadline = time.monotonic() + linger_s
        self._closing.add(client)

    def _serve(self, client: _Client) -> None:
        """Answer this client's queued lines in order until one leaves its reply pending."""
        self._runnable.discard(client)
        for _ in range(_LINES_PER_TURN):
            if client.poll is not None or not client.lines or client.closed:
                break
            line = client.lines.popleft()
            self._stats["requests"] += 1
            if line is None:
                client.lines.clear()
                client.queued_bytes = 0
                self._send(
                    client,
                    error_reply(
                        None,
                        "line_too_long",
                        f"a line is over {MAX_LINE_BYTES} bytes, the most a request may have; "
                        "this connection is closed now: reconnect and send shorter requests",
                    ),
                )
                break
            client.queued_bytes -= len(line)
            self._request(client, line)
        else:
            if client.lines and client.poll is None:
                self._runnable.add(client)  # the rest next turn, after the others
        if client.eof and not client.lines and client.poll is None and not client.closing:
            self._begin_closing(client)  # answered all it asked before it hung up

    def _request(self, client: _Client, line: bytes) -> None:
        try:
            rid, cmd, args = parse_request(line)
        except BadRequest as e:
            self._send(client, error_reply(e.request_id, e.code, e.message))
            return
        try:
            result = self._handler(cmd, args)
        except RequestRefused as e:
            self._send(client, error_reply(rid, str(e.code), str(e.message)))
            return
        except Exception as e:
            self._send(client, self._internal(rid, cmd, "raised", e))
            return
        self._result(client, rid, cmd, result, first=True)

    def _result(self, client: _Client, rid: Any, cmd: str, result: Any, *, first: bool) -> None:
        if isinstance(result, dict):
            reply = ok_reply(rid, result)
            try:
                data = encode(reply)
            except (TypeError, ValueError) as e:
                self._send(client, self._internal(rid, cmd, "gave a reply JSON cannot carry", e))
                return
            self._count_reply(ok=True)
            client.out += data
        elif first and callable(result):
            client.poll, client.poll_id, client.poll_cmd = result, rid, cmd
            client.poll_due = time.monotonic() + POLL_INTERVAL_S
            self._polling.add(client)
        else:
            what = "handler" if first else "poll function"
            detail = TypeError(f"the {what} returned {type(result).__name__}, not a dict")
            self._send(client, self._internal(rid, cmd, "gave no reply", detail))

    def _poll(self, client: _Client) -> None:
        poll, rid, cmd = client.poll, client.poll_id, client.poll_cmd
        assert poll is not None
        if client.eof and _peer_gone(client.sock):
            self._close_client(client)  # nobody left to answer
            return
        try:
            result = poll()
        except RequestRefused as e:
            self._end_poll(client)
            self._send(client, error_reply(rid, str(e.code), str(e.message)))
            return
        except Exception as e:
            self._end_poll(client)
            self._send(client, self._internal(rid, cmd, "raised while polled", e))
            return
        if result is None:
            client.poll_due = time.monotonic() + POLL_INTERVAL_S
            return
        self._end_poll(client)
        self._result(client, rid, cmd, result, first=False)

    def _end_poll(self, client: _Client) -> None:
        client.poll = None
        self._polling.discard(client)

    def _internal(self, rid: Any, cmd: str, how: str, exc: BaseException) -> dict[str, Any]:
        self._report(f"control request {cmd!r} {how}: {type(exc).__name__}: {exc}")
        return error_reply(
            rid,
            "internal",
            f"the server failed on {cmd!r} ({type(exc).__name__}: {exc}); this is a bug in "
            "ecp-rt: report it with the service's log",
        )

    def _send(self, client: _Client, reply: dict[str, Any]) -> None:
        """Queue an error reply (made here, so JSON can always carry it)."""
        self._count_reply(ok=False)
        client.out += encode(reply)

    def _count_reply(self, *, ok: bool) -> None:
        self._stats["replies"] += 1
        if not ok:
            self._stats["errors"] += 1

    def _flush(self, client: _Client) -> None:
        """Give the kernel what it takes now; drop a client whose unread replies pass the bound;
        finish closing once the last reply is out."""
        if client.out:
            try:
                sent = client.sock.send(client.out)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:  # it hung up
                self._close_client(client)
                return
            del client.out[:sent]
        if len(client.out) > self._max_pending:
            self._stats["clients_dropped"] += 1
            self._close_client(client)
            return
        if client.closing and not client.out and not client.shut:
            if client.eof:
                self._close_client(client)
                return
            client.shut = True
            with contextlib.suppress(OSError):
                client.sock.shutdown(socket.SHUT_WR)  # it reads EOF after the last reply
        self._watch(client)

    def _watch(self, client: _Client) -> None:
        """Point the selector at what this client needs now."""
        assert self._sel is not None
        events = 0
        if not client.eof and (client.closing or client.queued_bytes < _MAX_QUEUED_INPUT):
            events |= selectors.EVENT_READ
        if client.out:
            events |= selectors.EVENT_WRITE
        if events == client.events:
            return
        if client.events == 0:
            self._sel.register(client.sock, events, client)
        elif events == 0:
            self._sel.unregister(client.sock)
        else:
            self._sel.modify(client.sock, events, client)
        client.events = events

    def _close_client(self, client: _Client) -> None:
        if client.closed:
            return
        client.closed = True
        if client.events and self._sel is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(client.sock)
        client.events = 0
        if self._clients.get(client.sock.fileno()) is client:
            del self._clients[client.sock.fileno()]
        self._refused.discard(client)
        self._runnable.discard(client)
        self._polling.discard(client)
        self._closing.discard(client)
        client.poll = None
        client.lines.clear()
        client.out.clear()
        client.sock.close()
