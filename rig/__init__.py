"""rigd: rig configuration, the `rigd` CLI and the daemon that wires the stages."""

__version__ = "0.1.0"
