"""Plant models of the emulated boards: pure dynamics and per-tick steppers."""
