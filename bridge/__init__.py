"""The motion supervisor: configuration, rope-to-screw allocation, the SYNC cycle, safety, telemetry, CAN logs."""
