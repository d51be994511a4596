"""The two protocol nodes, without I/O: the device's (:mod:`.device`) and the controller's (:mod:`.controller`).

Each turns frames into frames: ``DeviceFirmware.tick()`` steps the board and says what to send,
``ControllerNode`` checks, decodes, steps the law and encodes. The same two objects run in real
time (:mod:`rig.realtime.loops`) and in lockstep (:mod:`rig.sim.lockstep`).
"""
