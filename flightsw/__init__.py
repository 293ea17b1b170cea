"""flightsw: flight software for an air-bearing spacecraft platform.

The 500 Hz tick (:mod:`flightsw.tick.pipeline`) reads motion-capture poses, estimates
velocity, runs the guidance, a PD or SAC position controller and an attitude PD, and
allocates force and torque to the nozzles. Configuration: :mod:`flightsw.config`.
"""

__version__ = "0.1.0"
