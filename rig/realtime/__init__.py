"""Running the nodes on the wall clock: the 1 kHz clock, the loops, OS settings, the processes.

- :mod:`.clock`: the absolute-deadline tick clock and its statistics;
- :mod:`.sched`: the real-time OS settings (scheduler, memory locking, CPU latency);
- :mod:`.loops`: the device and controller loops around the two sans-IO nodes;
- :mod:`.processes`: starting, watching and stopping the rig's processes;
- :mod:`.conductor`: ``rig run``, the bus server, recorder, device and controller together;
- :mod:`.summary`: the end-of-run table; :mod:`.timeouts`: start-up deadlines.
"""
