"""The recording channels live on a Foxglove WebSocket server (``foxglove-sdk``)."""

from __future__ import annotations

import json

from backend.recording.channels import channel_schemas


class FoxgloveLive:
    """The recording channels served live on a Foxglove WebSocket (``foxglove-sdk``).

    Foxglove (or PlotJuggler's Foxglove bridge client) connects to ``ws://host:port``; messages
    are only encoded while someone subscribes.
    """

    def __init__(self, host: str, port: int):
        import foxglove

        self._context = foxglove.Context()
        self.server = foxglove.start_server(name="csr-console", host=host, port=port, context=self._context)
        self.port = self.server.port
        self._channels = {}
        for topic, (name, schema) in channel_schemas().items():
            self._channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
                message_encoding="json", context=self._context)

    @property
    def active(self) -> bool:
        return any(ch.has_sinks() for ch in self._channels.values())

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is not None and channel.has_sinks():
            channel.log(data, log_time=log_time_ns)

    def stop(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self.server.stop()
