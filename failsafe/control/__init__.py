"""The birotor's maths: the landing planner, the reduced-attitude design and the controllers.

Pure: no sockets, no clocks, no pymavlink.  Imports only :mod:`failsafe.model`.
"""
