"""meha-rig: the rig runner, sessions, live twin and reports (uses `drivers` and `model`)."""

__version__ = "0.1.0"
