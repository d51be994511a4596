"""Runs without the wall clock: the two nodes in lockstep and what is built on it.

- :mod:`.lockstep`: device and controller nodes stepped together, same frames as real time;
- :mod:`.replay`: a recording back onto a bus, or offline through a controller;
- :mod:`.faultcampaign`: every fault kind once; :mod:`.campaigns`: campaign files at scale;
- :mod:`.tune`, :mod:`.sweep`, :mod:`.reproduce`: tuning, frequency responses, the papers' results.
"""
