"""Stable-Baselines3 PPO on an SPNets env, two ways: the project's trainer function and plain SB3.

    python examples/sb3_ppo.py [--out runs/examples/sb3_ppo] [--timesteps 64]

Needs the ``sb3`` extra (``pip install -e ".[sb3]"``; ``scripts/setup.sh`` installs it with ``test``).
The env is a coarse Pouring on the state vector with 16-step episodes, 2 copies simulated in one batch,
and a budget of ``--timesteps`` env steps: enough to see the loop run, not to learn anything (the measured
runs are in ``docs/learning.md``; the command-line equivalent is ``train.py train ppo``).

1. ``spnets_gym.policies.sb3.train_sb3(EnvSpec, PPOConfig)``: a plain function that writes no files and
   returns ``(policy, state, rows)``: an :class:`SB3Policy`, a resumable training state and one metrics
   row per rollout.
2. ``stable_baselines3.PPO`` directly on ``SB3VecEnv(spec.make_vector_env(...))``: the batched env as an
   SB3 ``VecEnv`` (one SPNet call steps every copy), for your own SB3 code, callbacks and wrappers.

Writes ``ppo_train_sb3.zip`` and ``ppo_direct.zip`` (SB3 models, ``PPO.load``) into ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from gymnasium.vector import AutoresetMode
from stable_baselines3 import PPO

from spnets_gym.envs.sb3 import SB3VecEnv
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.policies.sb3 import PPOConfig, train_sb3


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/examples/sb3_ppo"))
    parser.add_argument("--timesteps", type=int, default=64)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    # The environment: scene, overrides merged over its defaults, observation mode ("pixels" -> CnnPolicy).
    spec = EnvSpec(scene="pouring", overrides={"spacing": 0.02, "target_grams_max": 200.0, "episode_steps": 16},
                   obs_mode="state")

    # 1. The project's trainer: PPO on the batched env (SB3's VecMonitor added), rows handed back.
    config = PPOConfig(total_timesteps=args.timesteps, num_envs=2, n_steps=16, batch_size=16, n_epochs=2,
                       checkpoint_every=10**9, seed=0)
    policy, state, rows = train_sb3(spec, config)
    for row in rows:
        mean_return = row["rollout/ep_rew_mean"]  # None until a copy has finished an episode
        shown = "-" if mean_return is None else f"{mean_return:.3f}"
        print(f"train_sb3: {row['timesteps']:4d} steps, mean episode return {shown}, "
              f"value loss {row['train/value_loss']:.4f}")
    policy.model.save(args.out / "ppo_train_sb3.zip")  # policy.model is the SB3 PPO; state resumes training
    print(f"train_sb3 state keys: {sorted(state)}")

    # 2. Plain SB3. The batched vector env must not autoreset itself: SB3VecEnv resets finished copies as SB3
    #    expects (and puts "terminal_observation" into their infos).
    venv = SB3VecEnv(spec.make_vector_env(2, autoreset_mode=AutoresetMode.DISABLED))
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, n_epochs=2, seed=0, verbose=0)
    model.learn(total_timesteps=args.timesteps)
    observations = venv.reset()                                    # (2, D) float32 state vectors
    actions, _ = model.predict(observations, deterministic=True)   # (2, 1) in [-1, 1] (cup angular velocity)
    observations, rewards, dones, infos = venv.step(actions)
    print(f"direct PPO: {model.num_timesteps} steps; actions {[round(float(a), 3) for a in actions.ravel()]}, "
          f"rewards {[round(float(r), 4) for r in rewards]}, grams_poured {[info['grams_poured'] for info in infos]}")
    model.save(args.out / "ppo_direct.zip")
    venv.close()
    print(f"wrote {args.out / 'ppo_train_sb3.zip'} and {args.out / 'ppo_direct.zip'}")


if __name__ == "__main__":
    main()
