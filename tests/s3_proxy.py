"""A loopback TCP proxy in front of the test S3 server, which a test can cut and restore.

``cut()`` closes the listening socket and every open connection, so the next request gets
"connection refused" (curl code 7) and a request in flight "connection reset", as a blip of
the network or a restarting endpoint gives them; ``restore()`` listens on the same port
again. Clients point at ``proxy.endpoint`` instead of the server's own.
"""

from __future__ import annotations

import socket
import threading
import time
from urllib.parse import urlsplit


class CuttableProxy:
    def __init__(self, upstream: str):
        up = urlsplit(upstream)
        self.upstream = (up.hostname, up.port)
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            self.port = probe.getsockname()[1]
        self.endpoint = f"http://127.0.0.1:{self.port}"
        self._lock = threading.Lock()
        self._conns: set[socket.socket] = set()
        self._listener: socket.socket | None = None
        self.cuts: list[tuple[float, float | None]] = []  # (cut at, restored at), monotonic s
        self.restore()

    def __enter__(self) -> CuttableProxy:
        return self

    def __exit__(self, *exc) -> None:
        self.cut()

    @property
    def is_cut(self) -> bool:
        return self._listener is None

    def restore(self) -> None:
        with self._lock:
            if self._listener is not None:
                return
            s = socket.socket()
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", self.port))
            s.listen(64)
            self._listener = s
            if self.cuts and self.cuts[-1][1] is None:
                self.cuts[-1] = (self.cuts[-1][0], time.monotonic())
        threading.Thread(target=self._accept, args=(s,), daemon=True).start()

    def cut(self) -> None:
        with self._lock:
            if self._listener is None:
                return
            listener, self._listener = self._listener, None
            conns, self._conns = self._conns, set()
            self.cuts.append((time.monotonic(), None))
        _close(listener)
        for c in conns:
            _close(c)

    def cut_for(self, seconds: float) -> threading.Thread:
        """Cut now and restore after ``seconds``, in the background."""
        self.cut()
        t = threading.Timer(seconds, self.restore)
        t.daemon = True
        t.start()
        return t

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return  # cut
            try:
                server = socket.create_connection(self.upstream)
            except OSError:
                _close(client)
                continue
            with self._lock:
                if self._listener is not listener:  # cut meanwhile
                    _close(client)
                    _close(server)
                    continue
                self._conns |= {client, server}
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(1 << 16):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            with self._lock:
                self._conns -= {src, dst}
            _close(src)
            _close(dst)


def _close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    s.close()
