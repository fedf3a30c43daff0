"""Where the primary score's window starts: the first second a policy's answer to the attack
can show in the scored quantity, derived from the env's config (never tuned).

Chain from the attack launch to the scored per-second value (docs/protocol.md, "The scoring
window"), every term read from :class:`~derbench.envs.config.EnvConfig` or the observer:

1. the first decision at or after the launch: ``ceil(attack_start_s / step_s) * step_s``
   (the policy cannot answer an attack before a decision after it);
2. every defending inverter has switched to the new curve: ``+ delay_max_s``;
3. the inverters' output follows the new setpoints through the output low-pass filter
   ``H_o`` (``w_out`` rad/s): ``+ ceil(1 / w_out)``, its time constant, the mean delay of a
   first-order lag (a cascade's mean delay is the sum of its stages' time constants);
4. oscillation only, the observer that turns voltages into VO: its delayed difference
   (``STEP_BUFFER`` s in the past, ``vo_observer="device"``; none for ``"channel"``) and its
   low-pass ``LP_l``: ``+ STEP_BUFFER + ceil(1 / vo_l)``. VI is read from each second's
   voltages directly, so imbalance adds nothing here.

Defaults (step 30 s, launch 200 s, delay 4 s, ``w_out`` 0.1, ``vo_l`` 0.1, buffer 4 s):
oscillation 210 + 4 + 10 + 4 + 10 = 238 s, imbalance 210 + 4 + 10 = 224 s. The window ends
with the attack (``attack_end_s``) or the episode.
"""

from __future__ import annotations

import math

from derbench.der.observers import STEP_BUFFER
from derbench.envs.config import EnvConfig

__all__ = ["scoring_window", "window_terms"]


def window_terms(cfg: EnvConfig, task: str) -> dict[str, int]:
    """The terms of the window's start (see the module docstring), in seconds."""
    decision = math.ceil(cfg.attack_start_s / cfg.step_s) * cfg.step_s
    terms = {
        "first_decision_s": int(decision),
        "switching_delay_s": int(cfg.delay_max_s),
        "output_filter_s": int(math.ceil(1.0 / cfg.w_out)),
    }
    if task == "oscillation":
        terms["observer_delay_s"] = STEP_BUFFER if cfg.vo_observer == "device" else 0
        terms["observer_filter_s"] = int(math.ceil(1.0 / cfg.vo_l))
    return terms


def scoring_window(cfg: EnvConfig, task: str) -> tuple[int, int]:
    """``[start, end)`` in controlled seconds of the primary score's window."""
    start = sum(window_terms(cfg, task).values())
    end = cfg.attack_end_s if cfg.attack_end_s is not None else cfg.episode_s
    return int(min(start, end)), int(end)
