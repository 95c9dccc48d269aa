"""The daemon's data model: the airframe, rotations, strict TOML loading, flyability and flight records.

The lowest layer: it imports nothing else of the project.
"""
