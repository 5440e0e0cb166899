"""The ``clusterslam bench`` benchmarks, each printing figures and writing a report:
``slam`` (SLAM step and world speed), ``thesis`` (thesis Tables 5.1-5.7), ``slam_accuracy``
(real logs against their references), ``merge_pairs`` (merge strategies on real map pairs;
``merge_replays`` merges two replayed halves of a log).

Entry: each module's ``main(args)``. Read ``thesis.py`` first.
"""
