"""The daemon's pure core: telemetry records and their assembly, the detectors, the state
machine, the landing at engagement and the state prediction.

No sockets, no clocks, no pymavlink: time comes in with every call.
"""
