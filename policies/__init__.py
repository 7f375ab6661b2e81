"""Policies and trainers of spnets-gym (installed as ``spnets_gym.policies``).

- :mod:`~spnets_gym.policies.base`: the :class:`Policy` interface (zero and scripted policies);
- :mod:`~spnets_gym.policies.mpc`: gradient MPC;
- :mod:`~spnets_gym.policies.evaluate`: the one evaluation every policy goes through;
- :mod:`~spnets_gym.policies.networks`: the paper's CNN policy, an MLP, :class:`NetworkPolicy`;
- :mod:`~spnets_gym.policies.critic`: the SHAC-style value for the analytic-gradient trainer's window tails;
- :mod:`~spnets_gym.policies.apg`: the analytic-policy-gradient trainer (paper §5.3), a plain function;
- :mod:`~spnets_gym.policies.distill`: gradient MPC distilled into a policy network by DAgger, a plain function;
- :mod:`~spnets_gym.policies.sb3`: Stable-Baselines3 PPO / SAC as a plain function, and :class:`SB3Policy`.

The trainers write no files: the jobs (:mod:`spnets_gym.jobs.train`, :mod:`spnets_gym.jobs.evaluate`) own the run
folders, checkpoints, resume, Ctrl-C and reports.

Modules are imported on use (the package imports nothing, so ``spnets_gym.policies.apg`` works without SB3).
"""

__all__: list[str] = []
