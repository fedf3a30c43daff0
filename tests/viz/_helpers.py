"""Helpers of the viz tests."""

import torch

# Short episodes with the attack inside them: 90 controlled seconds, attack from 30 s.
SHORT = dict(episode_s=90, attack_start_s=30)


def write_policy(path, *, task="imbalance", feeder="ieee37", seed=0):
    """A non-zero MLP policy file (the trainers' format) for ``task`` / ``feeder``."""
    from derbench.algos.checkpoint import save_policy
    from derbench.algos.policies import make_policy, policy_arch

    torch.manual_seed(seed)
    arch = policy_arch(kind="mlp", obs_dim=9, action_low=[-0.1] * 3, action_high=[0.1] * 3, hidden=(8,))
    policy = make_policy(arch, zero_init=False)
    with torch.no_grad():
        for p in policy.net.parameters():
            p.add_(0.5)  # clearly non-zero offsets
    return save_policy(path, policy, {"algo": "adam-ars", "task": task, "feeder": feeder})
