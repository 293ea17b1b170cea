"""ground: the ground station (daemon and CLI) that deploys builds to platforms, starts
and aborts runs, receives telemetry and collects logs."""
