"""A viser client on the wire, for tests: decode the server's frames, encode client messages.

A server frame is a 16-byte header (decompressed and compressed sizes of the message pack,
little-endian uint64), the zstd-compressed msgpack of ``{"messages": [...], ...}``, then raw
binary buffers. A client message is the plain msgpack of one message's serializable dict.
This uses viser's message classes, so it is tied to the pinned viser version.
"""

from __future__ import annotations

from typing import Any

import msgspec
import zstandard
from viser import _messages

DECOMPRESSOR = zstandard.ZstdDecompressor()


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
