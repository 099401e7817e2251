"""Routing decisions between the vehicle link and the ground stations, as plain values (SPEC §5).

Sans-I/O: :class:`Router` looks at a frame's header (and, for the few messages that
matter, a byte or two of its payload) and returns a :class:`Route`; the service does what
it says. The router keeps, per vehicle system id, what routing needs: the autopilot's
component id, when its HEARTBEAT was last seen (liveness), and whether our estimate is
ready to stand in for its attitude. Times are seconds on the vehicle link's clock.

Rules:

* **Vehicle → ground stations.** Every frame, bytes unchanged (MAVLink 2 signatures
  survive), except

  - ``REPLACE``: with ``--replace-attitude``, the autopilot's own ATTITUDE and
    ATTITUDE_QUATERNION: the service sends ours of the same type in its place, with the
    dropped frame's sequence number (see below), as long as the vehicle is live and our
    estimate is ready; otherwise the vehicle's frame is forwarded.

  A COMMAND_ACK addressed to our component (the answer to our stream request) is
  inspected and still forwarded: dropping it would leave a gap in the autopilot's sequence
  numbers, which a ground station counts as a lost packet.

* **Ground station → vehicle.** Every frame unless ``--no-uplink`` (``DROP_UPLINK``),
  except a COMMAND_LONG/COMMAND_INT addressed to our component (``ANSWER``: the service
  answers it) and frames that carry a vehicle's own ids or ours (``DROP_LOOP``: a routing
  loop echoing them back). Frames are not forwarded between ground stations.

* **Liveness.** A vehicle is live while its autopilot's HEARTBEAT (``autopilot`` not
  MAV_AUTOPILOT_INVALID, ``type`` not a GCS) is at most ``stale_s`` (3 s) old. Nothing may be
  sent under the system id of a vehicle that is not live (:meth:`Router.live`): any
  message from that system id keeps a ground station's link-lost timer from firing.
  Changes are reported once each (:meth:`Router.take_changes`).

**Sequence numbers under ``--replace-attitude``.** A ground station counts lost packets per
(system id, component id) from the gaps in the sequence numbers (QGroundControl:
``MAVLinkProtocol``, expected = previous + 1 mod 256). Our messages under the autopilot's
component must therefore not add numbers to its sequence, and the autopilot's forwarded
frames cannot be renumbered (their bytes, and so signatures, stay unchanged). So each of our
frames takes the slot of the autopilot frame it replaces: same sequence number, sent at the
point in the stream where that frame would have gone. The ground station sees the
autopilot's sequence without a gap or repeat, at the autopilot's attitude rate; our
full-rate stream stays under ``--compid`` with its own sequence.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field

from bridge.logs.codec import Frame
from bridge.logs.imu_messages import BY_MSGID

logger = logging.getLogger(__name__)

__all__ = ["Action", "Liveness", "Route", "Router", "VehicleRouting"]

HEARTBEAT = 0
PARAM_VALUE = 22
ATTITUDE = 30
ATTITUDE_QUATERNION = 31
REQUEST_DATA_STREAM = 66
COMMAND_INT = 75
COMMAND_LONG = 76
COMMAND_ACK = 77
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_CMD_SET_MESSAGE_INTERVAL = 511
STALE_S = 3.0
IMU_MSGIDS = frozenset(BY_MSGID)
ATTITUDE_MSGIDS = frozenset((ATTITUDE, ATTITUDE_QUATERNION))


class Action(enum.Enum):
    FORWARD = "forward"  # send the bytes on unchanged
    REPLACE = "replace"  # vehicle attitude: send ours in its sequence slot instead
    ANSWER = "answer"  # a command addressed to us: not forwarded, the service answers
    DROP_UPLINK = "uplink disabled"
    DROP_LOOP = "routing loop"


@dataclass(frozen=True, slots=True)
class Route:
    """What to do with one frame. ``inspect``: the service must decode it (IMU sample, HEARTBEAT,
    parameter, acknowledgement, stream request, the vehicle's attitude for a recording)."""

    action: Action
    inspect: bool = False


FORWARD = Route(Action.FORWARD)
FORWARD_INSPECT = Route(Action.FORWARD, True)
REPLACE = Route(Action.REPLACE)
REPLACE_INSPECT = Route(Action.REPLACE, True)
ANSWER = Route(Action.ANSWER, True)
DROP_UPLINK = Route(Action.DROP_UPLINK)
DROP_LOOP = Route(Action.DROP_LOOP)


@dataclass(frozen=True)
class Liveness:
    """A vehicle became live (its HEARTBEAT is back) or stale (missing for ``stale_s``)."""

    sysid: int
    live: bool
    silent_s: float  # for a return: how long it was missing


@dataclass
class VehicleRouting:
    """Routing state of one vehicle (system id)."""

    sysid: int
    autopilot_compid: int | None = None
    autopilot: tuple[int, int] | None = None  # (MAV_AUTOPILOT, MAV_TYPE) of its flight controller's HEARTBEAT
    last_heartbeat: float | None = None
    live: bool = False
    estimate_ready: bool = False
    replaced: int = 0  # vehicle attitude frames replaced by ours
    heartbeats: int = 0


def payload_byte(frame: Frame, offset: int) -> int:
    """Byte ``offset`` of a frame's payload; 0 beyond its end (MAVLink 2 trims trailing zeros)."""
    header = 10 if frame.version == 2 else 6
    plen = frame.buf[1]
    return frame.buf[header + offset] if offset < plen else 0


def payload_u16(frame: Frame, offset: int) -> int:
    return payload_byte(frame, offset) | (payload_byte(frame, offset + 1) << 8)


@dataclass
class RouterStats:
    forwarded_down: int = 0
    replaced: int = 0
    acks_for_us: int = 0
    forwarded_up: int = 0
    answered: int = 0
    dropped_uplink: int = 0
    dropped_loop: int = 0


@dataclass
class Router:
    """Per-frame routing decisions (see the module docstring).

    ``compid``: our component id; ``replace_attitude``: ``--replace-attitude``; ``uplink``:
    forward ground-station traffic to the vehicle; ``inspect_vehicle_attitude``: also ask to
    decode the vehicle's ATTITUDE/ATTITUDE_QUATERNION (for a recording).
    """

    compid: int = 200
    replace_attitude: bool = False
    uplink: bool = True
    inspect_vehicle_attitude: bool = False
    stale_s: float = STALE_S
    vehicles: dict[int, VehicleRouting] = field(default_factory=dict)
    stats: RouterStats = field(default_factory=RouterStats)
    _changes: list[Liveness] = field(default_factory=list)

    def vehicle(self, sysid: int) -> VehicleRouting:
        v = self.vehicles.get(sysid)
        if v is None:
            v = self.vehicles[sysid] = VehicleRouting(sysid)
        return v

    # ------------------------------------------------------------------ vehicle → GCS
    def from_vehicle(self, frame: Frame, now: float) -> Route:
        """Decide a frame that came from the vehicle link."""
        msgid = frame.msgid
        if msgid in IMU_MSGIDS:
            self.stats.forwarded_down += 1
            return FORWARD_INSPECT
        if msgid == HEARTBEAT:
            self._heartbeat(frame, now)
            self.stats.forwarded_down += 1
            return FORWARD
        if msgid in ATTITUDE_MSGIDS:
            v = self.vehicles.get(frame.sysid)
            if (self.replace_attitude and v is not None and v.live and v.estimate_ready
                    and frame.compid == (v.autopilot_compid or 1)):
                v.replaced += 1
                self.stats.replaced += 1
                return REPLACE_INSPECT if self.inspect_vehicle_attitude else REPLACE
            self.stats.forwarded_down += 1
            return FORWARD_INSPECT if self.inspect_vehicle_attitude else FORWARD
        if msgid == COMMAND_ACK:
            self.stats.forwarded_down += 1
            if (frame.sysid in self.vehicles and payload_byte(frame, 8) == frame.sysid
                    and payload_byte(frame, 9) == self.compid):
                self.stats.acks_for_us += 1
                return FORWARD_INSPECT
            return FORWARD
        if msgid == PARAM_VALUE:
            self.stats.forwarded_down += 1
            return FORWARD_INSPECT
        self.stats.forwarded_down += 1
        return FORWARD

    def _heartbeat(self, frame: Frame, now: float) -> None:
        if payload_byte(frame, 5) == MAV_AUTOPILOT_INVALID or payload_byte(frame, 4) == MAV_TYPE_GCS:
            return
        v = self.vehicle(frame.sysid)
        if v.autopilot_compid is None:
            v.autopilot_compid = frame.compid
            v.autopilot = (payload_byte(frame, 5), payload_byte(frame, 4))
        elif frame.compid != v.autopilot_compid:
            return
        v.heartbeats += 1
        if not v.live:
            silent = 0.0 if v.last_heartbeat is None else now - v.last_heartbeat
            v.live = True
            self._changes.append(Liveness(frame.sysid, True, silent))
        v.last_heartbeat = now

    # ------------------------------------------------------------------ GCS → vehicle
    def from_gcs(self, frame: Frame) -> Route:
        """Decide a frame that came from a ground station."""
        v = self.vehicles.get(frame.sysid)
        if v is not None and (frame.compid == self.compid or frame.compid == v.autopilot_compid):
            self.stats.dropped_loop += 1
            return DROP_LOOP
        msgid = frame.msgid
        if msgid == COMMAND_LONG or msgid == COMMAND_INT:
            target = payload_byte(frame, 30)
            if payload_byte(frame, 31) == self.compid and target in self.vehicles:
                self.stats.answered += 1
                return ANSWER
            if not self.uplink:
                self.stats.dropped_uplink += 1
                return DROP_UPLINK
            self.stats.forwarded_up += 1
            return FORWARD_INSPECT if payload_u16(frame, 28) == MAV_CMD_SET_MESSAGE_INTERVAL else FORWARD
        if not self.uplink:
            self.stats.dropped_uplink += 1
            return DROP_UPLINK
        self.stats.forwarded_up += 1
        return FORWARD_INSPECT if msgid == REQUEST_DATA_STREAM else FORWARD

    # ------------------------------------------------------------------ liveness
    def live(self, sysid: int) -> bool:
        """May we send under this system id now? (Its autopilot's HEARTBEAT is fresh.)"""
        v = self.vehicles.get(sysid)
        return v is not None and v.live

    def set_estimate_ready(self, sysid: int, ready: bool = True) -> None:
        self.vehicle(sysid).estimate_ready = ready

    def tick(self, now: float) -> None:
        """Mark vehicles whose HEARTBEAT is older than ``stale_s`` as not live."""
        for v in self.vehicles.values():
            if v.live and v.last_heartbeat is not None and now - v.last_heartbeat > self.stale_s:
                v.live = False
                self._changes.append(Liveness(v.sysid, False, now - v.last_heartbeat))

    @property
    def has_changes(self) -> bool:
        return bool(self._changes)

    def take_changes(self) -> list[Liveness]:
        """The liveness changes since the last call, oldest first."""
        if not self._changes:
            return []
        out, self._changes = self._changes, []
        return out
