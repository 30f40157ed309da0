"""The recording channels live on a Foxglove WebSocket server (``foxglove-sdk``)."""

from __future__ import annotations

import time

from foxglove.websocket import ServerListener

from backend.recording.channels import recording_channels


class FoxgloveLive:
    """The recording channels served live on a Foxglove WebSocket (``foxglove-sdk``): the same
    topics, schemas and encodings as a recording's (:func:`~backend.recording.channels.recording_channels`).

    Foxglove (or PlotJuggler's Foxglove bridge client) connects to ``ws://host:port``; messages
    are only encoded while someone subscribes. A latched message (:meth:`latch`: the URDF on
    ``/robot_description``, the scene on ``/csr/scene``) is sent again to every client that
    subscribes to its channel later.
    """

    def __init__(self, host: str, port: int):
        import foxglove

        self._context = foxglove.Context()
        self._latched: dict[str, bytes] = {}          # topic -> its latched message
        self._channels = {}
        for spec in recording_channels():
            self._channels[spec.topic] = foxglove.Channel(
                spec.topic, schema=foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding,
                                                   data=spec.schema_data),
                message_encoding=spec.message_encoding, context=self._context)
        self.server = foxglove.start_server(name="csr-console", host=host, port=port, context=self._context,
                                            server_listener=_Listener(self))
        self.port = self.server.port

    @property
    def active(self) -> bool:
        """Whether any channel has a subscriber."""
        return any(ch.has_sinks() for ch in self._channels.values())

    def wants(self, topic: str) -> bool:
        """Whether ``topic``'s channel has a subscriber."""
        channel = self._channels.get(topic)
        return channel is not None and channel.has_sinks()

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is not None and channel.has_sinks():
            channel.log(data, log_time=log_time_ns)

    def latch(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """``data`` is ``topic``'s message from now on: sent now to its subscribers, and again
        (stamped then) whenever a client subscribes to it later."""
        self._latched[topic] = data          # a dict store: the server's thread reads it without a lock
        self.log(topic, data, log_time_ns)

    def _subscribed(self, topic: str) -> None:
        data = self._latched.get(topic)
        if data is not None:
            self.log(topic, data, time.time_ns())

    def stop(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self.server.stop()


class _Listener(ServerListener):
    """The server's callbacks (its own thread; the others are ServerListener's, which do nothing):
    a new subscriber gets the channel's latched message."""

    def __init__(self, live: FoxgloveLive):
        self._live = live

    def on_subscribe(self, client, channel) -> None:
        self._live._subscribed(channel.topic)
