"""The daemon's I/O: the asyncio service (sockets, tasks, timers), its event log, the flight
log (.tlog) and the restart state.
"""
