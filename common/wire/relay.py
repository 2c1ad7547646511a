"""A TCP relay on 127.0.0.1 that can play a network partition: while partitioned it forwards
nothing and drops nothing (TCP backs up until the peers give up on the link, as across a real
partition), and when restored it forwards again. ``moddec soak`` and the fault tests put it
between some processes and their router."""

from __future__ import annotations

import socket
import threading


class Relay:
    """A TCP relay from 127.0.0.1:<port> to 127.0.0.1:<target> whose traffic can be held, as a
    network partition holds it (nothing is forwarded, nothing dropped: TCP backs up until the
    peers give up on the link), and let go again."""

    def __init__(self, target: int) -> None:
        self.target, self.open, self.closed = target, threading.Event(), False
        self.open.set()
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(16)
        self.port = self.listener.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while not self.closed:
            try:
                conn, _ = self.listener.accept()
                up = socket.create_connection(("127.0.0.1", self.target), timeout=5)
                up.settimeout(None)
            except OSError:
                continue
            for a, b in ((conn, up), (up, conn)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, a: socket.socket, b: socket.socket) -> None:
        try:
            while True:
                self.open.wait()
                data = a.recv(65536)
                if not data:
                    break
                self.open.wait()    # what was in flight when the partition began is held too
                b.sendall(data)
        except OSError:
            pass
        finally:
            for s in (a, b):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    def partition(self) -> None:
        self.open.clear()

    def restore(self) -> None:
        self.open.set()

    def close(self) -> None:
        self.closed = True
        self.open.set()
        self.listener.close()
