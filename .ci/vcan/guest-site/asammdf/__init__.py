"""Hides asammdf inside the vcan guest (on PYTHONPATH there only).

``import can`` tries ``import asammdf`` (python-can's MF4 support), which pulls in
pandas and sympy: about 4 s per process on the host, a minute in the emulated
guest. Nothing in the vcan group writes MF4, so there it is absent.
"""

raise ImportError("asammdf is hidden in the vcan guest (.ci/vcan/guest-site)")
