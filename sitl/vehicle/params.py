"""The vehicle's parameter protocol: PARAM_REQUEST_READ, PARAM_REQUEST_LIST and PARAM_SET.

The parameters are the core's (:data:`sitl.vehicle.core.PARAM_SPECS`, PX4 names); integers
go bytewise in the float field, as PX4 encodes them.  A refused PARAM_SET gets a PARAM_ERROR
and then the PARAM_VALUE with the value unchanged.
"""

from __future__ import annotations

import struct

from failsafe.mavlink import dialect
from sitl.vehicle.core import PARAM_NAMES, PARAM_SPECS

d = dialect

INT_PARAM_TYPES = (
    d.MAV_PARAM_TYPE_UINT8,
    d.MAV_PARAM_TYPE_INT8,
    d.MAV_PARAM_TYPE_UINT16,
    d.MAV_PARAM_TYPE_INT16,
    d.MAV_PARAM_TYPE_UINT32,
    d.MAV_PARAM_TYPE_INT32,
)


class Params:
    """Serves ``vehicle``'s parameters; refusals and changes are ``notices``
    (:class:`~sitl.vehicle.notices.Notices`)."""

    def __init__(self, vehicle, notices):
        self.vehicle = vehicle
        self.notices = notices

    def value(self, index: int):
        """PARAM_VALUE of the parameter ``index``."""
        name = PARAM_NAMES[index]
        kind = PARAM_SPECS[name][0]
        value = self.vehicle.params[name]
        if kind == "int":
            raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]  # PX4 bytewise encoding
            ptype = d.MAV_PARAM_TYPE_INT32
        else:
            raw = float(value)
            ptype = d.MAV_PARAM_TYPE_REAL32
        return d.MAVLink_param_value_message(name.encode(), raw, ptype, len(PARAM_NAMES), index)

    def on_read(self, msg, src, link, addr) -> None:
        if msg.param_index >= 0:
            if msg.param_index < len(PARAM_NAMES):
                link.send(self.value(msg.param_index), addr)
            return
        name = msg.param_id
        if name in PARAM_SPECS:
            link.send(self.value(PARAM_NAMES.index(name)), addr)

    def on_list(self, msg, src, link, addr) -> None:
        for i in range(len(PARAM_NAMES)):
            link.send(self.value(i), addr)

    def on_set(self, msg, src, link, addr) -> None:
        name = msg.param_id
        if name not in PARAM_SPECS:
            self._refused(msg, src, link, addr, d.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            self.notices.notice(("param", "unknown"), f"Parameter {name!r} unknown")
            return
        if msg.param_type in INT_PARAM_TYPES:
            value = float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
        else:
            value = float(msg.param_value)
        before = self.vehicle.params[name]
        res = self.vehicle.set_param(name, value)
        if res.ok:
            if self.vehicle.params[name] != before:
                self.notices.notice(("param", name, "ok"), f"param {res.text}", "info", status=None)
        else:
            self._refused(msg, src, link, addr, d.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
            self.notices.notice(("param", name), res.text)
        link.send(self.value(PARAM_NAMES.index(name)), addr)

    def _refused(self, msg, src, link, addr, error: int) -> None:
        """PARAM_ERROR (MAVLink's answer to a refused PARAM_SET, which QGC and MAVSDK read) before
        the PARAM_VALUE with the unchanged value, so a client knows at once why it was refused."""
        raw = msg.param_id.encode("ascii", errors="replace")[:16]
        link.send(d.MAVLink_param_error_message(src[0], src[1], raw, -1, error), addr)
