"""Declarative test campaigns in lockstep: a TOML file, many seeded runs, one results table.

- :mod:`rig.sim.campaigns.spec`: the campaign file and the runs it stands for;
- :mod:`rig.sim.campaigns.execute`: one run, a pure function of its spec (any process, any machine);
- :mod:`rig.sim.campaigns.runner`: in-process, a local process pool or a Dask cluster; the journal
  that makes an interrupted campaign resume;
- :mod:`rig.sim.campaigns.report`: the Parquet table, the summary, the plots.

``rig campaign run FILE`` (:mod:`rig.cli.campaign`) puts them together.
"""
