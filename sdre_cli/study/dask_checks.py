"""What keeps a Dask study from hanging: the probe of a scheduler address, and the watch of its workers.

:func:`scheduler_identity` is a real Dask handshake, bounded in time and in memory.

``dask.distributed``'s own comm trusts its peer: the first 8 bytes it reads are
the length of the message to allocate. Pointed at a port where something else
listens, it hangs (a listener that never writes) or allocates exabytes (an
HTTP server's ``HTTP/1.1`` read as a length). So for ``tcp://`` the probe
speaks the Dask wire protocol itself on a plain socket: it sends the handshake
and an ``identity`` request, and reads the scheduler's handshake and identity
with every length checked against a bound before anything is allocated, all
within one deadline. Only a peer that passed this is handed to a
``distributed.Client``. Other schemes (``tls://``, ``ucx://``, ...) go through
distributed's comm, under the same deadline but without the length bounds.

The framing (as ``distributed.comm.tcp`` writes it): an 8-byte little-endian
length, then that many bytes: a frame count, the frame lengths and the first
frames (``distributed.protocol.utils.pack_frames``); the frames that did not fit
follow, with the lengths given. A message is ``distributed.protocol.dumps`` of a
msgpack-able dict.

:class:`WorkerWatch` notices, while a study runs, a cluster that has had no
worker for ``--scheduler-wait`` seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import pickle
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

HANDSHAKE_MAX_BYTES = 64 * 1024
"""The most a Dask handshake may take (bytes; a real one is about 60): anything longer is not Dask."""

IDENTITY_MAX_BYTES = 64 * 1024 * 1024
"""The most the scheduler's identity reply may take (bytes; about 1 kB plus 0.5 kB per worker)."""

WORKER_POLL_S = 1.0
"""How often (s) a running Dask map checks that the cluster still has a worker."""

_RETRY_S = 0.2
"""Pause between connection attempts while nothing listens (s): a scheduler being started still comes in."""


class ProbeError(Exception):
    """The address does not lead to a Dask scheduler; the message says what was found there (one line)."""


class ProbeTimeout(ProbeError):
    """Nothing accepted a connection at the address within the deadline."""


class WorkerWatch:
    """While a map runs, on a thread of its own: notice a cluster that has had no worker for ``wait_s``.

    Then it sets :attr:`starved` and calls ``cancel`` (which cancels the map's tasks), so that the map,
    blocked waiting for a result no worker will compute, wakes up and can say so.
    """

    def __init__(self, client: Any, wait_s: float, cancel: Callable[[], None]):
        self.starved = False
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._watch, args=(client, wait_s, cancel), name="sdre-dask-worker-watch", daemon=True
        )
        self._thread.start()

    def _watch(self, client: Any, wait_s: float, cancel: Callable[[], None]) -> None:
        since: float | None = None
        while not self._stop.wait(min(WORKER_POLL_S, max(0.05, wait_s / 4))):
            try:
                threads = sum(client.nthreads().values())
            except Exception:  # the connection is in trouble: the map hears of it itself
                continue
            if threads:
                since = None
                continue
            since = time.monotonic() if since is None else since
            if time.monotonic() - since >= wait_s:
                self.starved = True
                with contextlib.suppress(Exception):
                    cancel()
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2 * WORKER_POLL_S)  # a call to a scheduler that hangs must not hold the map


def _shown(data: bytes) -> str:
    """The first line of what a peer sent, readable (at most 40 characters)."""
    line = data.split(b"\n", 1)[0].rstrip(b"\r")[:40]
    return repr(line.decode("latin-1"))


class _Wire:
    """A blocking socket read against one deadline; every wait is bounded by the time left."""

    def __init__(self, sock: socket.socket, deadline: float, timeout_s: float):
        self.sock, self.deadline, self.timeout_s = sock, deadline, timeout_s
        self.seen = b""  # the peer's first bytes, to show when they are not Dask

    def read(self, n: int, what: str) -> bytes:
        chunks, got = [], 0
        while got < n:
            left = self.deadline - time.monotonic()
            if left <= 0:
                raise ProbeError(f"it accepted the connection but sent no complete {what} within {self.timeout_s:g} s")
            self.sock.settimeout(left)
            try:
                chunk = self.sock.recv(min(n - got, 1 << 20))
            except TimeoutError:
                continue
            except ConnectionError:  # reset, as a close with our bytes unread is
                chunk = b""
            except OSError as exc:
                raise ProbeError(f"the connection failed during the {what} ({exc.strerror or exc})") from None
            if not chunk:
                raise ProbeError(f"it closed the connection before sending a complete {what}")
            chunks.append(chunk)
            got += len(chunk)
            if len(self.seen) < 64:
                self.seen += chunk[:64]
        return b"".join(chunks)

    def message(self, max_bytes: int, what: str) -> Any:
        """One Dask message, decoded without unpickling anything; every length is checked before it is read."""
        from distributed.protocol import loads
        from distributed.protocol.utils import unpack_frames

        (head,) = struct.unpack("<Q", self.read(8, what))
        if not 16 <= head <= max_bytes:
            self._more()
            raise ProbeError(f"something other than Dask answers there (it sent {_shown(self.seen)})")
        body = self.read(head, what)
        (n_frames,) = struct.unpack_from("<Q", body)
        try:
            if 8 * (1 + n_frames) > head:  # the frame lengths alone would not fit: not Dask
                raise ValueError(n_frames)
            frames, missing = unpack_frames(body, partial=True)
        except Exception:  # lengths that do not add up (struct.error, AssertionError, ...)
            raise ProbeError(f"something other than Dask answers there (it sent {_shown(self.seen)})") from None
        if sum(missing) > max_bytes - head:
            raise ProbeError(f"something other than Dask answers there (a {what} of {head + sum(missing)} bytes)")
        frames += [self.read(n, what) for n in missing]
        try:
            return loads(frames, deserialize=False)
        except Exception:
            raise ProbeError(f"something other than Dask answers there (it sent {_shown(self.seen)})") from None

    def _more(self) -> None:
        """Read a little more of what a non-Dask peer sent (its first line), for at most 0.2 s in all."""
        end = min(self.deadline, time.monotonic() + 0.2)
        try:
            while b"\n" not in self.seen and len(self.seen) < 64 and time.monotonic() < end:
                self.sock.settimeout(max(0.001, end - time.monotonic()))
                chunk = self.sock.recv(64)
                if not chunk:
                    return
                self.seen += chunk
        except OSError:
            return


def _frame(msg: dict[str, Any]) -> bytes:
    """``msg`` as distributed's TCP comm writes it."""
    from distributed.protocol import dumps
    from distributed.protocol.utils import pack_frames

    packed = pack_frames(dumps(msg))
    return struct.pack("<Q", len(packed)) + packed


def _connect(host: str, port: int, deadline: float, timeout_s: float) -> socket.socket:
    """A TCP connection to ``host:port``, retried while refused until ``deadline``."""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise ProbeTimeout(f"nothing answers within {timeout_s:g} s")
        try:
            return socket.create_connection((host, port), timeout=left)
        except OSError:  # refused, unreachable, name not resolved yet: keep trying until the deadline
            time.sleep(min(_RETRY_S, max(0.0, deadline - time.monotonic())))


def _identity_tcp(host: str, port: int, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    sock = _connect(host, port, deadline, timeout_s)
    try:
        # A Dask peer ignores handshake keys it does not know; the line break in this one makes a
        # line-based server (HTTP, SMTP, ...) answer our bytes at once instead of waiting for a line.
        hello = {
            "compression": None,
            "python": tuple(sys.version_info[:3]),
            "pickle-protocol": pickle.HIGHEST_PROTOCOL,
            "sdre-probe": "\r\n\r\n",
        }
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            sock.sendall(_frame(hello) + _frame({"op": "identity", "reply": True}))
        except ConnectionError:
            raise ProbeError("it closed the connection before sending a complete Dask handshake") from None
        except OSError as exc:  # a timeout included: our 100 bytes fit any socket buffer, so the peer is wedged
            raise ProbeError(f"the connection failed during the Dask handshake ({exc.strerror or exc})") from None
        wire = _Wire(sock, deadline, timeout_s)
        theirs = wire.message(HANDSHAKE_MAX_BYTES, "Dask handshake")
        if not (isinstance(theirs, dict) and "pickle-protocol" in theirs):
            raise ProbeError(f"something other than Dask answers there (it sent {_shown(wire.seen)})")
        return wire.message(IDENTITY_MAX_BYTES, "identity reply")
    finally:
        sock.close()


def _identity_comm(address: str, timeout_s: float) -> Any:
    """The identity through distributed's own comm (schemes other than tcp), under one deadline, on its own loop."""
    from distributed.comm import connect
    from distributed.core import send_recv

    async def ask() -> Any:
        comm = await connect(address, timeout=timeout_s)
        box["connected"] = True
        try:
            return await send_recv(comm, op="identity")
        finally:
            comm.abort()

    async def bounded() -> Any:
        return await asyncio.wait_for(ask(), timeout_s)

    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["ok"] = asyncio.run(bounded())
        except BaseException as exc:  # handed to the caller
            box["error"] = exc

    # A daemon thread (its own event loop, so this works under a running loop too): should the
    # comm ignore its cancellation, the caller still returns, and the process can exit.
    thread = threading.Thread(target=run, name="sdre-dask-probe", daemon=True)
    thread.start()
    thread.join(timeout_s + 2.0)
    if "ok" in box:
        return box["ok"]
    exc = box.get("error")
    timed_out = thread.is_alive() or isinstance(exc, (TimeoutError, asyncio.TimeoutError))
    if not box.get("connected") and (timed_out or isinstance(exc, OSError)):  # connect() retries until its timeout
        raise ProbeTimeout(f"nothing answers within {timeout_s:g} s")
    if timed_out:
        raise ProbeError(f"it accepted the connection but completed no Dask handshake within {timeout_s:g} s")
    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    raise ProbeError(f"the handshake failed ({first})")


def scheduler_identity(address: str, timeout_s: float) -> dict[str, Any]:
    """The identity of the Dask scheduler at ``address``, within ``timeout_s``.

    Parameters
    ----------
    address : str
        A Dask address, for example ``tcp://127.0.0.1:8786``.
    timeout_s : float
        The deadline for the whole probe (s): connecting (retried while refused) and the handshake.

    Returns
    -------
    dict
        The scheduler's ``identity`` reply: ``type``, ``id``, ``address``, ``n_workers``, ``total_threads``, ...

    Raises
    ------
    ValueError, TypeError
        ``address`` is not a Dask address (an unknown scheme, no port).
    ProbeTimeout
        Nothing accepted a connection within ``timeout_s``.
    ProbeError
        Something answered, but not a Dask scheduler: the message says what was seen.
    """
    from distributed.comm.addressing import parse_address, parse_host_port
    from distributed.comm.registry import get_backend

    scheme, loc = parse_address(address)
    get_backend(scheme)  # an unknown scheme is not an address
    if scheme in ("tcp", "tls", "ws", "wss"):
        host_port = parse_host_port(loc)  # no port: not an address
    if scheme == "tcp":
        identity = _identity_tcp(*host_port, timeout_s)
    else:  # the comm's own errors (a TLS setting missing, ...) say what failed, in ProbeError
        identity = _identity_comm(address, timeout_s)
    if not (isinstance(identity, dict) and "n_workers" in identity and "total_threads" in identity):
        kind = identity.get("type") if isinstance(identity, dict) else None
        what = f"a Dask {kind}" if isinstance(kind, str) and kind.isidentifier() else "a Dask server"
        raise ProbeError(f"{what} answers there, not a scheduler")
    return identity
