"""`navctl deploy foxglove`: one vehicle's bus live on a Foxglove WebSocket
server (foxglove-sdk), under exactly the channels and JSON schemas the
flight recorder writes (navctl.deploy.recorder.channels / Documents), so
Foxglove opens a live flight as it opens a recording: the depth camera as a
`foxglove.RawImage`, pose, path and goal for the 3D panel, the pilot's
commands with sub-policy and attention, telemetry, bridge state, and what
failed to decode."""

from __future__ import annotations

import threading
import time
from typing import Callable

from navctl.common.wire import protocol as P
from navctl.deploy.recorder import TOPICS, Documents, channels, refusal


class LiveServer:
    """Subscribes to one vehicle's keys and logs each message to its Foxglove
    channel; `port` 0 takes a free port (see `.port`)."""

    def __init__(self, session, vehicle: str, host: str = "127.0.0.1", port: int = 8765,
                 log: Callable[[str], None] = print):
        import foxglove

        self.context = foxglove.Context()   # its own, so two servers in one process keep apart
        self.channels = {kind: foxglove.Channel(topic, schema=schema, context=self.context)
                         for kind, (topic, schema) in channels(vehicle).items()}
        self.server = foxglove.start_server(name=f"navctl {vehicle}", host=host, port=port, context=self.context)
        self.counts: dict[str, int] = {}
        self.documents, self.lock = Documents(), threading.Lock()   # Zenoh calls back from several threads
        keys = P.VehicleKeys(vehicle).all()
        self._subs = [session.declare_subscriber(keys[k], lambda s, k=k: self._on(k, s)) for k in TOPICS]
        log(f"foxglove: vehicle {vehicle!r} live at ws://{host}:{self.port} (open it in Foxglove)")

    @property
    def port(self) -> int:
        return self.server.port

    def _on(self, kind: str, sample) -> None:
        now = time.time_ns()
        payload = sample.payload.to_bytes()
        with self.lock:
            try:
                docs = self.documents(kind, P.decode(payload, kind))
            except P.ProtocolError as e:
                docs = [("rejected", refusal(kind, e, len(payload)), now, 0)]
            for channel, doc, stamp, _ in docs:
                self.channels[channel].log(doc, log_time=stamp)
                self.counts[channel] = self.counts.get(channel, 0) + 1

    def close(self) -> dict[str, int]:
        for s in self._subs:
            s.undeclare()
        self.server.stop()
        for c in self.channels.values():
            c.close()
        return dict(self.counts)
