"""The ground station's side of the bus: control orders and goals out;
telemetry, bridge state and the pilot's commands in (used by `navctl deploy
control`, `goal` and `fly`)."""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from navctl.common.wire import protocol as P


class Ground:
    def __init__(self, session, vehicle: str):
        self.vehicle = vehicle
        self.keys = P.VehicleKeys(vehicle)
        self.telemetry: P.Telemetry | None = None
        self.bridge: P.BridgeState | None = None
        self.command: P.Command | None = None
        self.events: list[str] = []
        self.modes: list[str] = []
        self.changed = threading.Condition()
        self._pubs = {t.kind: P.publisher(session, t) for t in (self.keys.control, self.keys.goal)}
        self._subs = [session.declare_subscriber(t, lambda s, t=t: self._on(s, t))
                      for t in (self.keys.telemetry, self.keys.bridge, self.keys.command)]

    def _on(self, sample, topic: P.Topic) -> None:
        try:
            msg = P.decode_sample(sample, topic)
        except P.ProtocolError:
            return
        kind = topic.kind
        with self.changed:
            if kind == "telemetry":
                self.telemetry = msg
                if not self.modes or self.modes[-1] != msg.mode:
                    self.modes.append(msg.mode)
            elif kind == "command":
                self.command = msg
            else:
                self.bridge = msg
                if msg.event:
                    self.events.append(msg.event)
            self.changed.notify_all()

    def wait_for_listener(self, kind: str, timeout_s: float = 5.0) -> bool:
        """True once a subscriber (the bridge, the pilot) matches our publisher:
        a one-shot order sent before that would reach nobody."""
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            if self._pubs[kind].matching_status.matching:
                return True
            time.sleep(0.02)
        return False

    def send(self, action: str) -> None:
        msg = P.Control(self.vehicle, time.time_ns(), time.time(), action)
        P.decode(P.encode(msg), "control")  # an unknown action fails here, not at the bridge
        self._pubs["control"].put(P.encode(msg))

    def goal(self, x: float, y: float, timeout_s: float = 10.0) -> bool:
        """Send a goal until the pilot's commands carry it (a one-shot put
        could reach nobody if the pilot is still joining); True if confirmed."""
        deadline = time.time() + timeout_s
        while True:
            self._pubs["goal"].put(P.encode(P.Goal(self.vehicle, time.time_ns(), time.time(), float(x), float(y))))
            if self.wait(lambda g: g.command is not None and bool(np.allclose(g.command.goal, (x, y))),
                         min(1.0, max(0.0, deadline - time.time()))):
                return True
            if time.time() >= deadline:
                return False

    def wait(self, test: Callable[["Ground"], bool], timeout_s: float) -> bool:
        """Block until `test(self)` holds (checked at every report) or the timeout."""
        deadline = time.time() + timeout_s
        with self.changed:
            while not test(self):
                left = deadline - time.time()
                if left <= 0:
                    return False
                self.changed.wait(left)
        return True

    def position(self) -> np.ndarray | None:
        return None if self.telemetry is None else self.telemetry.position

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        for p in self._pubs.values():
            p.undeclare()
