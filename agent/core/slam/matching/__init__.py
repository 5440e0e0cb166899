"""Scan matching for the SLAM: a scan's endpoints against a grid.

- ``scan_matcher``: the likelihood field of a grid and Gauss-Newton refinement on it (with
  a small exhaustive search when the refinement is poor): tracking's matcher.
- ``branch_and_bound``: the wide-window correlative search over max-pooled score maps
  (Olson 2009), for loop closure and for tracking when lost.

Entry: ``scan_matcher.match_scan`` and ``branch_and_bound.search``.
"""
