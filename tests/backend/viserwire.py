"""A minimal viser client for the tests: connect to a 3D scene's WebSocket and send what a
browser's viser client sends (msgpack messages named by their ``type``), as an attacker or a
second browser would. Uses viser's own message classes, so the wire format is viser's."""

from __future__ import annotations

import asyncio

import msgspec
import viser
import websockets
from viser import _messages

PROTOCOL = f"viser-v{viser.__version__}"


def _encode(message) -> bytes:
    return msgspec.msgpack.encode(message.as_serializable_dict())


def camera_message() -> bytes:
    return _encode(_messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.5, -0.8, 0.4), fov=0.9, near=0.01, far=100.0,
        image_height=600, image_width=800, look_at=(0.3, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0)))


def drag_messages(name: str, positions) -> list[bytes]:
    """A whole drag of the transform control ``name`` through ``positions`` (world, m)."""
    out = [_encode(_messages.TransformControlsDragStartMessage(name=name))]
    out += [_encode(_messages.TransformControlsUpdateMessage(name=name, wxyz=(1.0, 0.0, 0.0, 0.0),
                                                             position=tuple(float(v) for v in p)))
            for p in positions]
    return out


def click_message(origin, direction, modifier=None) -> bytes:
    """A click in the 3D view: the ray from the camera at ``origin`` along ``direction`` (world)."""
    return _encode(_messages.ScenePointerMessage(event_type="click", ray_origin=tuple(map(float, origin)),
                                                 ray_direction=tuple(map(float, direction)),
                                                 screen_pos=((0.5, 0.5),), modifier=modifier))


async def _send(url: str, messages: list[bytes], headers: dict, interval: float, hold_s: float) -> str:
    try:
        async with websockets.connect(url, subprotocols=[PROTOCOL], additional_headers=headers,
                                      max_size=None, open_timeout=10) as ws:
            await ws.send(camera_message())
            await asyncio.sleep(0.5)                       # the server registers the client
            for data in messages:
                await ws.send(data)
                await asyncio.sleep(interval)
            await asyncio.sleep(hold_s)
            return "sent"
    except websockets.InvalidStatus as exc:
        return f"refused {exc.response.status_code}"
    except websockets.ConnectionClosed as exc:
        return f"closed {exc.rcvd.code if exc.rcvd else None}"


def drag(url: str, name: str, positions, headers: dict | None = None, *, interval: float = 0.05,
         hold_s: float = 0.3) -> str:
    """Connect, drag ``name`` through ``positions``; 'sent', 'refused <status>' or 'closed <code>'."""
    return asyncio.run(_send(url, drag_messages(name, positions), headers or {}, interval, hold_s))


def click(url: str, origin, direction, headers: dict | None = None) -> str:
    """Connect and click once along the ray; 'sent', 'refused <status>' or 'closed <code>'."""
    return asyncio.run(_send(url, [click_message(origin, direction)], headers or {}, 0.05, 0.3))
