"""crowdfm: Crowd-FM robot navigation in dense human crowds.

One planning cycle: ``Observation`` (ego frame) -> ``Planner.plan`` -> ``Plan`` -> controller -> (v, omega).
"""

__version__ = "0.1.0"
