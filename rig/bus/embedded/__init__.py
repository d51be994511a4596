"""The embedded CAN bus: a cross-process virtual bus that behaves like a real one.

A server process per channel (:mod:`.server`) owns the bus timeline; nodes
are :class:`.client.EmbeddedBus` instances (python-can interface ``hilrig``)
that talk to it over a Unix socket.  Frames are serialised in arbitration
order and each holds the bus for its ISO 11898-1 bit time.
"""
