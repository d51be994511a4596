"""The emulated boards without their bus: plant, sensors, actuator, limit checks."""
