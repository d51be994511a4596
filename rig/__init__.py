"""hilrig: a hardware-in-the-loop test rig over CAN."""

__version__ = "0.1.0"
