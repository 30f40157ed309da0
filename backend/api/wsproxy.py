"""Relaying a browser's WebSocket to a server that listens on loopback only (the viser scene, the
Foxglove live server), after the checks of this service (the Host and Origin allow-lists of
:class:`backend.api.guard.HostGuard`). The loopback servers themselves check nothing of the kind."""

from __future__ import annotations

import asyncio

from fastapi import WebSocket

MAX_MESSAGE = 50 * 1024 * 1024        # bytes of one message (viser's own server allows as much)


async def relay(websocket: WebSocket, upstream_url: str, headers: dict[str, str] | None = None) -> None:
    """Connect to ``upstream_url`` with the browser's subprotocols and ``headers`` and pump
    frames both ways until either side closes."""
    import websockets

    try:
        upstream = await websockets.connect(upstream_url,
                                            subprotocols=list(websocket.scope.get("subprotocols", ())) or None,
                                            additional_headers=headers or {}, max_size=MAX_MESSAGE,
                                            compression=None, open_timeout=5)
    except (OSError, websockets.InvalidHandshake, asyncio.TimeoutError):
        await websocket.close(code=1011)
        return
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def browser_to_upstream():
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))

    async def upstream_to_browser():
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)

    tasks = [asyncio.create_task(browser_to_upstream()), asyncio.create_task(upstream_to_browser())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await upstream.close()
        try:
            await websocket.close()
        except Exception:  # noqa: BLE001 - already closed
            pass
