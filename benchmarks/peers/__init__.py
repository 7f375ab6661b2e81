"""Peer (non-spnets-gym) fluid solvers used as timing baselines in benchmarks."""
