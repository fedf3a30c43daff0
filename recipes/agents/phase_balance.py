"""A hand-written agent for the imbalance task: a plain callable on numpy arrays, scored with

    derbench score --task ieee37-imbalance-v1 --policy recipes/agents/phase_balance.py:act \\
        --out runs/board/cards/phase-balance_ieee37-imbalance-v1.json

Integral control of the phase voltages of the worst-imbalance bus: each decision moves a
phase's offset toward the mean of the three phases, by GAIN times its deviation. A positive
offset shifts that phase's Volt-VAR curve to higher voltages, so its inverters inject more
(absorb less) reactive power and raise the phase (docs/model.md); the low phase is pushed up.
The observation's layout is the env's (derbench/envs/feeder_env.py):
``[vo, vi / 0.1, q_avail, a_a, a_b, a_c, 20 (v_a - 1), 20 (v_b - 1), 20 (v_c - 1)]``.
"""

import numpy as np

GAIN = 1.0  # pu of offset per pu of phase deviation, per 30 s decision
ACTION_MAX = 0.1  # the action box, pu


def act(obs: np.ndarray) -> np.ndarray:
    """``[B, 9]`` observations -> ``[B, 3]`` per-phase offsets (pu)."""
    offsets, v = obs[..., 3:6], obs[..., 6:9] / 20.0
    return np.clip(offsets + GAIN * (v.mean(-1, keepdims=True) - v), -ACTION_MAX, ACTION_MAX)
