"""hilrig-example: a DC motor board (``motor``) and a position law for the servo valve board.

Installed, it adds the device ``motor`` (entry point ``hilrig.devices``) and the
law ``position-p`` (``hilrig.controllers``): ``rig run motor``,
``rig run hydraulic --controller position-p``.
"""
