"""I/O: the ports of the tick made real, and the bytes on disk.

- :mod:`.clock`: the clocks (monotonic for real time, virtual and lockstep for the
  simulator), behind the tick's ``Clock`` port; ``capture_offset_from_env``: the
  capture clock's injected offset (``FLIGHTSW_CAPTURE_CLOCK_OFFSET_S``).
- :mod:`.posein`: motion-capture poses over UDP (kernel-filtered, bounded, counted),
  signed ones checked by :mod:`.hmac256` (truncated HMAC-SHA256 without allocation).
- :mod:`.actuators`: the valves: GPIO PWM through rpi-lgpio, a PWM board over serial
  (pyserial), or UDP frames to the simulator; ``serial_open_reason``: why a serial
  port could not be opened, in words (hil says it the same way for its board's port).
- :mod:`.telemetry`: the live msgpack stream and the onboard log (writer and reader).
- :mod:`.logexport`: a log (or a simulation's series) out as CSV, NPZ, MATLAB .mat or
  Parquet, every value to the bit, with units and configuration (scipy and pyarrow
  imported only when asked for: the ``export`` extra).
- :mod:`.posenoise`: the motion capture's noise measured from a log's poses (``flightsw
  log noise``: what ``estimator.position_noise_m`` and ``attitude_noise_rad`` take).

Byte layouts are not here but in :mod:`flightsw.wire` (one module, documented in
docs/interfaces.md). Nothing here imports :mod:`flightsw.host` or
:mod:`flightsw.service` (import-linter).
"""

from flightsw.io.clock import (CAPTURE_OFFSET_ENV, ClockError, LockstepClock, MonotonicClock,
                               VirtualClock, capture_offset_from_env)
from flightsw.io.telemetry import (LiveStream, LogData, LogError, LogFormatError, LogWriter,
                                   Telemetry, read_log, read_log_bytes)
from flightsw.io.logexport import (EXPORT_FORMATS, Columns, Exported, ExportError, export,
                                   export_path, log_columns, require_extra)
from flightsw.io.actuators.serial_board import serial_open_reason

__all__ = ["MonotonicClock", "VirtualClock", "LockstepClock", "ClockError", "LiveStream",
           "LogWriter", "LogError", "LogData", "LogFormatError", "Telemetry", "read_log",
           "read_log_bytes", "EXPORT_FORMATS", "Columns", "Exported", "ExportError", "export",
           "export_path", "log_columns", "require_extra", "serial_open_reason",
           "CAPTURE_OFFSET_ENV", "capture_offset_from_env"]
