"""A viser client on the wire, for tests: decode the server's frames, encode client messages.

A server frame is a 16-byte header (decompressed and compressed sizes of the message pack,
little-endian uint64), the zstd-compressed msgpack of ``{"messages": [...], ...}``, then raw
binary buffers. A client message is the plain msgpack of one message's serializable dict.
This uses viser's message classes, so it is tied to the pinned viser version.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import zstandard
from viser import _messages

from tests.waiting import eventually

DECOMPRESSOR = zstandard.ZstdDecompressor()
GuiUpdate = _messages.GuiUpdateMessage


def decode_frame(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one server frame, as dicts with their ``type``."""
    size = int.from_bytes(frame[:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = DECOMPRESSOR.decompress(frame[16 : 16 + compressed], max_output_size=size)
    messages: list[dict[str, Any]] = msgspec.msgpack.decode(inner)["messages"]
    return messages


def encode(message: _messages.Message) -> bytes:
    """One client-to-server message on the wire."""
    return msgspec.msgpack.encode(message.as_serializable_dict())


def camera(width_px: int = 800, height_px: int = 600) -> bytes:
    """The camera report a browser sends first (viser counts a client connected after it)."""
    return encode(
        _messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(0.0, -3.0, 0.0),
            fov=1.3,
            near=0.01,
            far=100.0,
            image_height=height_px,
            image_width=width_px,
            look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0),
        )
    )


def gui_update(uuid: str, **updates: Any) -> bytes:
    """A client's change of a GUI element (a dropdown's value, a button's click)."""
    return encode(_messages.GuiUpdateMessage(uuid=uuid, updates=updates))


def gui_elements(messages: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """GUI elements created in these messages, by label: their uuid, type and props."""
    out: dict[str, dict[str, Any]] = {}
    for m in messages:
        props = m.get("props")
        if m["type"].startswith("Gui") and isinstance(props, dict) and "label" in props:
            out[str(props["label"])] = m
    return out


def camera_moves(messages: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The camera positions the server set in these messages."""
    return [m for m in messages if m["type"] == "SetCameraPositionMessage"]


class ViewClient:
    """A browser's side of one viser connection: everything received, kept in order.

    A reader thread collects the server's frames (a test client's receive blocks), until
    the connection closes.
    """

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.messages: list[dict[str, Any]] = []
        self.canvas_px = (800, 600)
        """The canvas size this client last reported."""
        self.closed = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            while True:
                frame = self.ws.receive_bytes()
                with self._lock:
                    self.messages.extend(decode_frame(frame))
        except Exception:  # closed: that ends the reading
            self.closed.set()

    def snapshot(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.messages)

    def wait_for(
        self,
        predicate: Callable[[list[dict[str, Any]]], object],
        timeout_s: float = 15.0,
        *,
        what: str = "the scene to send what was expected",
    ) -> list[dict[str, Any]]:
        """Everything received, once ``predicate`` holds for it."""
        return eventually(self.snapshot, timeout_s, until=predicate, what=what, interval_s=0.02)

    def ready(self, width_px: int = 800, height_px: int = 600) -> dict[str, dict[str, Any]]:
        """Report a camera, as a browser does, then wait for the tab's view; its elements.

        The scene builds a client's view (its boom, then its panel) and frames its camera
        last: once that camera is here, the whole view is.
        """
        self.canvas_px = (width_px, height_px)
        self.ws.send_bytes(camera(width_px, height_px))
        self.wait_for(
            lambda ms: "Load" in gui_elements(ms) and camera_moves(ms),
            what="the tab's panel and its camera",
        )
        return gui_elements(self.snapshot())

    def round_trip(self, timeout_s: float = 15.0) -> None:
        """Report a new canvas size and wait for the camera the scene frames for it.

        viser handles one connection's messages in the order they come and hands their
        callbacks to its thread pool in that order, and the scene answers a new canvas size
        with a camera of its own, on the same ordered stream as everything else it sends this
        client. Once that camera is here, every message sent before has been handled (a change
        it refused has had its chance to act) and everything the scene built for this client
        before has arrived. Call it after :meth:`ready`.
        """
        width_px, height_px = self.canvas_px
        self.canvas_px = (width_px + 1, height_px)  # always a new size: always a new camera
        seen = len(self.snapshot())
        self.ws.send_bytes(camera(*self.canvas_px))
        self.wait_for(
            lambda ms: camera_moves(ms[seen:]),
            timeout_s,
            what=f"the camera framed for a {self.canvas_px} canvas",
        )

    def send(self, data: bytes) -> None:
        self.ws.send_bytes(data)

    def markdown(self) -> list[str]:
        """Every markdown text the server sent, created or updated."""
        return self.markdown_of(self.snapshot())

    @staticmethod
    def markdown_of(messages: list[dict[str, Any]]) -> list[str]:
        out = []
        for m in messages:
            if m["type"] == "GuiMarkdownMessage":
                out.append(str(m["props"]["_markdown"]))
            elif m["type"] == "GuiUpdateMessage" and "_markdown" in m["updates"]:
                out.append(str(m["updates"]["_markdown"]))
        return out


def encode_frame(messages: list[_messages.Message]) -> bytes:
    """A server-to-client frame carrying ``messages`` (no binary buffers)."""
    inner = msgspec.msgpack.encode(
        {
            "messages": [m.as_serializable_dict() for m in messages],
            "timestampSec": time.perf_counter(),
            "binaryBufferLengths": [],
        }
    )
    compressed = zstandard.ZstdCompressor(level=1).compress(inner)
    return len(inner).to_bytes(8, "little") + len(compressed).to_bytes(8, "little") + compressed
