"""Faults to inject: their specification (:mod:`.specs`) and the bus wrapper that applies the bus
faults (:mod:`.bus`). Sensor faults act inside the board (:mod:`firmware_sim.sensor_faults`)."""
