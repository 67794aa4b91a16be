"""teleop-rt composition root: configuration, the operator link, retargeting, the control loop, the CLI."""

__version__ = "0.1.0"
