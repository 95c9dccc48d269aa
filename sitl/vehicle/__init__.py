"""The SITL vehicle (`sitl run`): its pure core, its healthy-quad autopilot and its MAVLink server."""
