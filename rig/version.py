"""The package version (a module of its own: importing it loads no other part of the rig)."""

__version__ = "0.1.0"
