"""Time series of a birotor flight: one row per control step.

Both the offline scenario runner and the daemon's flight log fill a :class:`FlightRecord`;
:func:`failsafe.tools.plots.plot_fig3` draws the paper's panels from either.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class FlightRecord:
    """One row per control step.  ``running_motors`` are the birotor's two motors (1-based)."""

    running_motors: tuple[int, int]
    controller: str = "paper_pid"
    t_s: list = field(default_factory=list)
    pos_ned_m: list = field(default_factory=list)
    ref_pos_ned_m: list = field(default_factory=list)
    attitude_error_rad: list = field(default_factory=list)
    uncontrolled_angle_rad: list = field(default_factory=list)
    yaw_rate_rad_s: list = field(default_factory=list)
    motor_cmd_rad_s: list = field(default_factory=list)
    saturated: list = field(default_factory=list)

    def append(
        self,
        t_s,
        pos_ned_m,
        ref_pos_ned_m,
        attitude_error_rad,
        uncontrolled_angle_rad,
        yaw_rate_rad_s,
        motor_cmd_rad_s,
        saturated,
    ):
        self.t_s.append(t_s)
        self.pos_ned_m.append(tuple(pos_ned_m))
        self.ref_pos_ned_m.append(tuple(ref_pos_ned_m))
        self.attitude_error_rad.append(attitude_error_rad)
        self.uncontrolled_angle_rad.append(uncontrolled_angle_rad)
        self.yaw_rate_rad_s.append(yaw_rate_rad_s)
        self.motor_cmd_rad_s.append(tuple(motor_cmd_rad_s))
        self.saturated.append(bool(saturated))

    @property
    def controlled_angle_name(self) -> str:
        return "thrust-axis" if self.controller == "reduced_attitude" else "pitch (arm frame)"

    @property
    def uncontrolled_angle_name(self) -> str:
        return "roll (arm frame)"

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "t_s": np.asarray(self.t_s, float),
            "pos_ned_m": np.asarray(self.pos_ned_m, float).reshape(-1, 3),
            "ref_pos_ned_m": np.asarray(self.ref_pos_ned_m, float).reshape(-1, 3),
            "attitude_error_rad": np.asarray(self.attitude_error_rad, float),
            "uncontrolled_angle_rad": np.asarray(self.uncontrolled_angle_rad, float),
            "yaw_rate_rad_s": np.asarray(self.yaw_rate_rad_s, float),
            "motor_cmd_rad_s": np.asarray(self.motor_cmd_rad_s, float).reshape(-1, 4),
            "saturated": np.asarray(self.saturated, bool),
        }
