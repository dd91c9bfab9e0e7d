"""AFRG telemetry bridge (Zenoh -> rerun)."""
