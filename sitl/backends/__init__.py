"""Our physics as the simulator of real firmware: ArduPilot SITL's JSON backend and PX4's HIL simulator."""
