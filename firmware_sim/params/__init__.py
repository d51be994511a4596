"""Parameter sets of the emulated boards, one module per device."""
