"""The ``clusterslam`` command line: launch a fleet of processes, watch it, score it, write a
report folder, and run the benchmarks.

Entry: ``cli.main`` (the ``clusterslam`` command). ``run.run_fleet`` starts the world and the
agents (``processes``), watches them (``observer``) and writes the report (``report``,
``outputs``); ``scoring/`` holds the metrics, ``bench/`` the benchmarks. Read ``run.py``
first.
"""
