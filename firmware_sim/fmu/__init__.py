"""The generic board whose plant is an FMU (``rig device fmu``; the map file: :mod:`rig.fmu`)."""
