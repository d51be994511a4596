"""Looking at a run: the Rerun view of a recording (:mod:`.view`), of a live run (:mod:`.live`), and
its PNG screenshot (:mod:`.screenshot`)."""
