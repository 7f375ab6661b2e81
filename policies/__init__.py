"""Policies and trainers of spnets-gym (installed as ``spnets_gym.policies``).

Gradient MPC, the analytic-gradient policy trainer and the Stable-Baselines3 glue live here; until
they land this package exports nothing.
"""

__all__: list[str] = []
