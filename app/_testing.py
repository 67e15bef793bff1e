"""A headless stand-in for a browser tab, for tests and benchmarks.

:class:`FakeClient` speaks viser's websocket protocol from Python: it connects with the
``viser-v<version>`` subprotocol, sends the first camera message (viser only counts a
client as connected, and only then runs GUI callbacks for it, after that message), sends
GUI and transform-control updates exactly as the web client does (msgpack dictionaries
with a ``"type"`` key), and decodes what the server broadcasts (the zstd-compressed
msgpack windows with trailing binary buffers), stamping each message with its arrival
time. This exercises the real path ``browser -> viser callback -> app`` without Chromium.

Not part of the app's runtime; nothing in :mod:`app` imports it.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import msgspec.msgpack
import numpy as np
import viser
import zstandard
from websockets.sync.client import ClientConnection, connect

__all__ = ["FakeClient", "Received"]


@dataclass(frozen=True)
class Received:
    """One message broadcast by the server, as decoded by :class:`FakeClient`.

    Attributes:
        t: ``time.perf_counter()`` when its websocket frame arrived.
        message: The message dictionary; binary placeholders are resolved to flat
            numpy arrays.
    """

    t: float
    message: dict[str, Any]

    @property
    def type(self) -> str:
        """The message type name, e.g. ``"SceneNodeUpdateMessage"``."""
        return str(self.message.get("type", ""))


def _decode_frame(raw: bytes) -> list[dict[str, Any]]:
    inner_len = int.from_bytes(raw[0:8], "little")
    comp_len = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + comp_len], max_output_size=inner_len)
    payload = msgspec.msgpack.decode(inner)
    offset = 16 + comp_len
    buffers: list[memoryview] = []
    view = memoryview(raw)
    for n in payload.get("binaryBufferLengths", ()):
        offset += (8 - offset % 8) % 8
        buffers.append(view[offset : offset + n])
        offset += n

    def resolve(value: Any) -> Any:
        if isinstance(value, dict):
            if "__binary_index" in value and "dtype" in value:
                return np.frombuffer(buffers[value["__binary_index"]], dtype=np.dtype(value["dtype"])).copy()
            return {k: resolve(v) for k, v in value.items()}
        if isinstance(value, list):
            return [resolve(v) for v in value]
        return value

    return [resolve(m) for m in payload.get("messages", ())]


class FakeClient:
    """A minimal viser client driven from Python.

    Args:
        port: Port of a running viser server on 127.0.0.1.
        timeout: Seconds to wait for the connection.

    Example::

        with FakeClient(port) as client:
            client.set_gui_value(handle, 3.0)
    """

    def __init__(self, port: int, *, host: str = "127.0.0.1", timeout: float = 10.0) -> None:
        self._ws: ClientConnection = connect(
            f"ws://{host}:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            open_timeout=timeout,
            max_size=None,
            compression=None,
        )
        self._lock = threading.Condition()
        self._received: list[Received] = []
        self._closed = False
        self._thread = threading.Thread(target=self._recv_loop, name="fake-viser-client", daemon=True)
        self._thread.start()
        # viser registers the client (and fires on_client_connect) on its first camera message.
        self.send({
            "type": "ViewerCameraMessage",
            "wxyz": [1.0, 0.0, 0.0, 0.0],
            "position": [3.0, 3.0, 3.0],
            "fov": 1.3,
            "near": 0.01,
            "far": 1000.0,
            "image_height": 720,
            "image_width": 1280,
            "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0],
        })

    def _recv_loop(self) -> None:
        try:
            for raw in self._ws:
                t = time.perf_counter()
                if not isinstance(raw, bytes):
                    continue
                msgs = _decode_frame(raw)
                with self._lock:
                    self._received.extend(Received(t, m) for m in msgs)
                    self._lock.notify_all()
        except Exception:  # noqa: BLE001 - the connection closing ends the loop
            pass
        finally:
            with self._lock:
                self._closed = True
                self._lock.notify_all()

    # -- sending --------------------------------------------------------------------------
    def send(self, message: dict[str, Any]) -> float:
        """Send one raw message dictionary; returns the send time (perf_counter)."""
        t = time.perf_counter()
        self._ws.send(msgspec.msgpack.encode(message))
        return t

    def set_gui_value(self, handle: Any, value: Any) -> float:
        """Send a GUI value update for ``handle`` as the web client does after user input."""
        return self.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": value}})

    def click(self, button: Any) -> float:
        """Click a GUI button."""
        return self.set_gui_value(button, True)

    def move_gizmo(self, name: str, position: Any, wxyz: Any, *, drag: bool = True) -> float:
        """Send a transform-control pose update (wrapped in drag start/end when ``drag``)."""
        if drag:
            self.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": ""})
        t = self.send({
            "type": "TransformControlsUpdateMessage",
            "name": name,
            "wxyz": [float(v) for v in wxyz],
            "position": [float(v) for v in position],
            "owner": "",
        })
        if drag:
            self.send({"type": "TransformControlsDragEndMessage", "name": name, "owner": ""})
        return t

    # -- receiving ------------------------------------------------------------------------
    def received(self) -> list[Received]:
        """A copy of everything received so far."""
        with self._lock:
            return list(self._received)

    def mark(self) -> int:
        """Index to pass as ``since`` to :meth:`wait_for` (only later messages count)."""
        with self._lock:
            return len(self._received)

    def wait_for(
        self, predicate: Callable[[dict[str, Any]], bool], *, since: int = 0, timeout: float = 10.0
    ) -> Received | None:
        """First message (from index ``since``) satisfying ``predicate``, or None on timeout."""
        deadline = time.monotonic() + timeout
        i = since
        with self._lock:
            while True:
                while i < len(self._received):
                    r = self._received[i]
                    i += 1
                    if predicate(r.message):
                        return r
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    return None
                self._lock.wait(left)

    @property
    def closed(self) -> bool:
        """True once the server closed the connection."""
        with self._lock:
            return self._closed

    def close(self) -> None:
        """Close the connection."""
        self._ws.close()
        self._thread.join(timeout=5.0)

    def __enter__(self) -> FakeClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
