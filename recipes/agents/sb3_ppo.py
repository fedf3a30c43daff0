"""A user's Stable-Baselines3 agent for the leaderboard: PPO on derbench's Gymnasium env, saved
as an SB3 zip that ``derbench score`` reads (docs/protocol.md, "Submit your agent").

    python recipes/agents/sb3_ppo.py --steps 1920 --out runs/sb3_ppo_imbalance.zip
    derbench score --task ieee37-imbalance-v1 --policy runs/sb3_ppo_imbalance.zip \\
        --out runs/board/cards/sb3-ppo_ieee37-imbalance-v1.json

Needs the ``sb3`` extra (``pip install 'derbench[sb3]'``). The env's actions are the unit box
(``normalize_actions=True``), which the scorer scales by the 0.1 pu action limit.
"""

import argparse

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

import derbench  # noqa: F401  (registers the derbench/ Gymnasium ids)

ENV_IDS = {"imbalance": "derbench/IEEE37-Imbalance-v0", "oscillation": "derbench/IEEE37-Oscillation-v0"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", choices=sorted(ENV_IDS), default="imbalance")
    p.add_argument("--steps", type=int, default=1920, help="env steps (30 s decisions) to learn for")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="the model's .zip")
    a = p.parse_args()
    torch.set_num_threads(1)  # small networks and tensors: more threads only spin
    assert ENV_IDS[a.task] in gym.registry, ENV_IDS[a.task]
    env = make_vec_env(ENV_IDS[a.task], n_envs=4, seed=a.seed)
    model = PPO("MlpPolicy", env, n_steps=96, batch_size=96, seed=a.seed, verbose=0)
    model.learn(a.steps)
    model.save(a.out)
    print(f"wrote {a.out} ({a.steps} env steps)")


if __name__ == "__main__":
    main()
