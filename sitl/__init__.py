"""The in-repo SITL: the paper's physics as a MAVLink vehicle, as the real firmware's simulator, and
the harnesses and studies around it (the ``sitl`` extra: ``pip install 'birotor-failsafe[sitl]'``)."""
