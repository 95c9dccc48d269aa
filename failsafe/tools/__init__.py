"""The command line (`failsafe ...`), the operator's fault injection (MAVSDK), flight-log reading
and plots, and the pymavlink tool launcher.
"""
