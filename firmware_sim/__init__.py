"""The emulated boards, one folder per device (``firmware_sim/<device>/``: parameters, plant, board,
DBC, EDS), and what every board shares: plausibility checks, sensor faults, scenario options.

The boards are the hardware without its bus; the CAN node around them is :mod:`rig.nodes.device`.
"""
