"""Publishing the camera worker's records over MAVLink 2 (``runwaynav vision-sensor``).

:class:`VisionPublisher` packs ``CameraExposure`` and ``VisionFix`` records with the codec of
``datasets.vision_mavlink`` (layout: ``docs/formats/vision-sensor.md``) and writes them on a
pymavlink connection, with the camera component's HEARTBEAT. It is thread-safe: the worker
calls :meth:`publish` from its capture and detector threads.
"""
from __future__ import annotations

import logging
import threading
from collections import Counter
from typing import Any

from datasets import vision_mavlink as vm
from datasets.errors import DatasetError
from datasets.records import CameraExposure, Record, VisionFix

log = logging.getLogger("runwaynav.vision_sensor")


class VisionPublisher:
    """MAVLink 2 output of a vision sensor.

    Args:
        connection: pymavlink connection string (``udpout:127.0.0.1:14550``, ``tcp:...``,
            a serial device).
        system_id, component_id: the sender's MAVLink ids (default 1 / 100, the camera).
        pose_message: ``odometry`` (default) or ``vision_position_estimate``.
        baud: serial baud rate.

    Raises:
        DatasetError: the connection cannot be opened.
    """

    def __init__(self, connection: str, system_id: int = 1,
                 component_id: int = vm.MAV_COMP_ID_CAMERA, *, pose_message: str = "odometry",
                 baud: int = 57600) -> None:
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import common

        if pose_message not in ("odometry", "vision_position_estimate"):
            raise ValueError(f"pose_message {pose_message!r}: odometry or vision_position_estimate")
        self.connection = connection
        self.pose_message = pose_message
        try:
            self._conn = mavutil.mavlink_connection(connection, baud=baud,
                                                    source_system=system_id,
                                                    source_component=component_id)
        except Exception as exc:  # pymavlink raises OSError, ValueError, serial errors...
            raise DatasetError(connection, f"cannot open the connection: {exc}") from exc
        self._mav = common.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._lock = threading.Lock()
        self.sent: Counter = Counter()
        self.errors = 0

    def _write(self, messages: list[Any]) -> None:
        with self._lock:
            for msg in messages:
                buf = msg.pack(self._mav)
                self._mav.seq = (self._mav.seq + 1) % 256  # as MAVLink.send does after packing
                try:
                    self._conn.write(buf)
                except OSError as exc:  # a peer gone, a serial adapter unplugged: count, go on
                    self.errors += 1
                    log.warning("%s: cannot send %s: %s", self.connection, msg.get_type(), exc)
                    continue
                self.sent[msg.get_type()] += 1

    def heartbeat(self) -> None:
        self._write([vm.heartbeat_message(self._mav)])

    def publish(self, record: Record) -> None:
        """Send a ``CameraExposure`` (CAMERA_TRIGGER) or a ``VisionFix`` (RWN_KEY + pose)."""
        try:
            if isinstance(record, CameraExposure):
                messages = [vm.trigger_message(self._mav, record.t_ns, record.frame_id)]
            elif isinstance(record, VisionFix):
                messages = vm.fix_messages(self._mav, record, self.pose_message)
            else:
                raise TypeError(f"cannot publish a {type(record).__name__}")
        except vm.VisionMessageError as exc:  # e.g. a latency beyond the format's 16 s
            with self._lock:
                self.errors += 1
            log.warning("%s: frame %d not sent: %s", self.connection, record.frame_id, exc)
            return
        self._write(messages)

    def close(self) -> None:
        try:
            self._conn.close()
        except OSError:
            pass
