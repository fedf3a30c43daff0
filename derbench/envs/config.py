"""Typed configuration of the feeder environment; every field documents itself.

Defaults are the paper's and its predecessor framework's values (model-facts.md; the paper's
appendix tables for the reward weights). ``EnvConfig.from_overrides`` turns keyword
overrides into a checked config: an unknown field or a wrong type is a clear ValueError.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from typing import Literal

from derbench.limits import EPISODE_S_MAX, ITERATIONS_MAX
from derbench.typed import check_ranges, coerce_value, did_you_mean

# Interval of each numeric field (tuples: of each element), checked by check_ranges at the end
# of __post_init__; a field left out is still checked to be finite.
RANGES = {
    "step_s": "[1, inf)",
    "episode_s": f"(0, {EPISODE_S_MAX}]",
    "warmup_s": f"[0, {EPISODE_S_MAX}]",
    "delay_max_s": "[0, inf)",
    "attack_start_s": "[0, inf)",
    "attack_end_s": "[0, inf)",
    "attack_share": "[0, 0.5]",
    "osc_offsets": "[-1, 1]",
    "imb_shift": "[-1, 1]",
    "generalisation_shares": "[0, 0.5]",
    "train_shares": "[0, 0.5]",
    "eval_shares": "[0, 0.5]",
    "n_train_windows": "[1, inf)",
    "load_scale": "[0, inf)",
    "pv_scale": "[0, inf)",
    "eval_load_scale": "[0, inf)",
    "eval_pv_scale": "[0, inf)",
    "tap_range": "[0, 16]",
    "load_level": "[0, inf)",
    "pv_level": "[0, inf)",
    "eta_default": "[0.5, 1.5]",
    "sbar_ratio": "(0, inf)",
    "w_meas": "(0, inf)",
    "w_out": "(0, inf)",
    "w_out_std": "[0, inf)",
    "osc_w_out": "(0, inf)",
    "action_max": "(0, inf)",
    "vo_frames": f"(0, {EPISODE_S_MAX}]",
    "vo_h": "(0, inf)",
    "vo_c": "(0, inf)",
    "vo_l": "(0, inf)",
    "vo_gain": "(0, inf)",
    "s_u": "[0, inf)",
    "s_y": "[0, inf)",
    "s_a": "[0, inf)",
    "s_0": "[0, inf)",
    "s_p": "[0, inf)",
    "failure_penalty": "[0, inf)",
    "tolerance": "(0, inf)",
    "max_iterations": f"(0, {ITERATIONS_MAX}]",
}


EARLIER_MODEL = dict(
    monitor="ll", sensing="ll", vo_observer="channel", vo_frames=1, reward_terms="indicator",
    windows="spread", regulator="fixed",
)
"""derbench's model before issue 8 (line-to-line sensing on IEEE 37, one VO observer per
channel, the paper's reward read literally, profile windows spread over the profile, fixed
regulator taps):
``make_env(..., **EARLIER_MODEL)``; its ARS normaliser had ``std_min=0``. docs/model.md, section 8."""


@dataclass(frozen=True)
class EnvConfig:
    # --- time --------------------------------------------------------------------------
    step_s: int = 30
    """Simulated seconds per agent decision (PyCIGAR's default; 20 in an older variant)."""
    episode_s: int = 700
    """Controlled seconds per episode (the last decision may cover fewer than ``step_s``)."""
    warmup_s: int = 50
    """Seconds simulated before the controlled episode so filters settle (PyCIGAR: 50)."""
    delay_max_s: int = 4
    """Each defending inverter applies a new setting after a random 0..delay_max_s s delay."""

    # --- attack ------------------------------------------------------------------------
    attack_start_s: int = 200
    """Controlled second at which the attack starts."""
    attack_end_s: int | None = None
    """Controlled second at which it stops (None: it lasts to the end of the episode)."""
    attack_share: float | None = None
    """Compromised share p of every inverter's capacity; None draws it per scenario."""
    rearm: bool = False
    """Re-arming attack variants (see ``derbench.der.attacks``)."""
    osc_offsets: tuple[float, ...] = (-0.001, 0.0, 0.0, 0.001, 0.002)
    """Oscillation attack: breakpoints relative to the mean voltage of the last 10 s (pu)."""
    imb_shift: tuple[float, ...] = (-0.1, 0.1, -0.1)
    """Imbalance attack: shift of the attacker curve on phases a, b, c (pu)."""

    # --- scenarios -----------------------------------------------------------------------
    scenarios: Literal["train", "eval", "heldout", "generalisation"] = "train"
    """'train' draws random scenarios; 'eval' cycles the fixed 8-scenario evaluation set at
    PyCIGAR's evaluation windows; 'heldout' the same shares at two windows no training draw
    uses; 'generalisation' draws training-like scenarios (random window, load, PV, regulator)
    at the shares ``generalisation_shares``, which the evaluation set does not hold."""
    windows: Literal["pycigar", "spread"] = "pycigar"
    """Profile windows: 'pycigar' trains on starts linspace(100, 11000, 10) and evaluates at
    100 and 11000 s (pycigar/utils/attack_generator.py); 'spread' spreads the training starts
    over the whole profile (derbench's earlier model)."""
    generalisation_shares: tuple[float, ...] = (0.25, 0.35, 0.45)
    """Attack shares of the 'generalisation' scenarios."""
    train_shares: tuple[float, ...] = (0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50)
    """Attack shares drawn in training (model-facts: 10, 15, ..., 50 %)."""
    eval_shares: tuple[float, ...] = (0.10, 0.20, 0.30, 0.40)
    """Attack shares of the evaluation set (x 2 profile windows = 8 scenarios)."""
    n_train_windows: int = 10
    """Profile start points across the 4 h profile used in training."""
    load_scale: tuple[float, float] = (0.9, 1.1)
    """Training range of the scenario's load scaling (evaluation: 1)."""
    pv_scale: tuple[float, float] = (0.9, 1.1)
    """Training range of the scenario's PV scaling (evaluation: 1)."""
    eval_load_scale: float = 1.0
    """Load scaling of the evaluation sets' scenarios ('eval', 'heldout'; the generalisation
    suite's 'scaling' member sets values outside the training range ``load_scale``)."""
    eval_pv_scale: float = 1.0
    """PV scaling of the evaluation sets' scenarios ('eval', 'heldout')."""
    regulator: Literal["control", "fixed"] | None = None
    """'control': the manifest's regulator under time-mode tap control (PyCIGAR's IEEE 37
    regulator circuits, data/ieee37busdata_regulator_attack/ieee37{,_b,_c}.dss: a three-phase
    regulator whose RegControl senses phase a, b or c, drawn per training scenario; phase a
    in the evaluation sets); 'fixed': fixed taps, one phase moved by up to ``tap_range``
    steps in training (derbench's earlier model). None keeps the manifest's ('control' on
    IEEE 37, 'fixed' on feeders without a [regulator_control])."""
    tap_range: int = 2
    """regulator='fixed', training: one random regulator phase moves by up to this many tap
    steps (0.625 %)."""
    load_level: float = 1.0
    """Multiplier of every load's profile (PyCIGAR's misc files: 'load scaling factor')."""
    pv_level: float = 1.0
    """Multiplier of every inverter's available PV ('solar scaling factor'); see docs/model.md."""
    freeze_profile: bool = False
    """Hold loads and PV at the first second of the window (steady-state studies, tests)."""

    # --- inverters -----------------------------------------------------------------------
    eta_default: tuple[float, ...] = (0.98, 1.01, 1.01, 1.04, 1.07)
    """Default Volt-VAR/Volt-Watt breakpoints (pu), PyCIGAR's ieee37 settings."""
    sbar_ratio: float = 1.1
    """Inverter rating Sbar over its peak PV output (the paper: 10 % oversized)."""
    w_meas: float = 1.0
    """Measurement low-pass filter H_M, rad/s (ieee37 settings; 1.2 in another variant)."""
    w_out: float = 0.1
    """Output low-pass filter H_o on p and q, rad/s (mean)."""
    w_out_std: float = 0.0
    """Std of w_out drawn per inverter and scenario (PyCIGAR: 0.02; benchmark mode: 0)."""
    osc_w_out: float | None = 0.3
    """Output filter (rad/s) the oscillation attack writes into the compromised parts at
    launch, i.e. it also shortens their response time (IEEE 1547 allows 1-90 s). None keeps
    w_out, PyCIGAR's literal setting, under which the attack only makes ~5 mV, VO ~0.008
    oscillations; 0.3 (tau 3.3 s) gives the paper's Fig. 6 magnitude. See docs/model.md."""
    action_max: float = 0.1
    """Bound of the per-phase breakpoint offset (pu)."""
    deploy: Literal["central", "local"] = "central"
    """'central': one agent sees the feeder's worst VO / VI and sets one offset per phase for
    every defending inverter (the paper). 'local': the deployed mode, one copy of the policy
    per inverter on local measurements at its nearest three-phase node, each setting its own
    offsets (observation ``[*B, N, 9]``, action ``[*B, N, 3]``, the feeder-wide reward; the
    paper's future work, docs/model.md section "Deployed agents")."""

    # --- sensing and observers -------------------------------------------------------------
    monitor: Literal["ln", "ll"] | None = None
    """Voltages watched for VO / VI: 'ln' node-to-ground magnitudes (PyCIGAR, AllBusMagPu),
    'll' line-to-line; None keeps the feeder manifest's ('ln' on every feeder)."""
    sensing: Literal["mean", "first", "ll"] | None = None
    """Voltage an inverter senses: 'mean' of its terminals' node-to-ground magnitudes
    (PyCIGAR, pseudo_api.get_node_voltage), 'first' terminal node, 'll' line-to-line across a
    delta load; None keeps the manifest's ('mean')."""
    vo_observer: Literal["device", "channel"] = "device"
    """'device': PyCIGAR's observer per inverter on its sensed voltage with the 4 s delayed
    window and step-rejection mask; reward and observation use its mean over devices and
    seconds. 'channel': one observer per monitored channel, no mask, the feeder's worst."""
    vo_frames: int = 6
    """Observation VO = max over this many last steps (PyCIGAR's frame stack, NUM_FRAMES)."""
    vo_h: float = 1.0
    """VO high-pass corner h, rad/s."""
    vo_c: float = 1e5
    """VO square gain c."""
    vo_l: float = 0.1
    """VO low-pass corner l, rad/s."""
    vo_gain: float = 0.04
    """VO output scaling."""

    # --- reward (paper eq. (rt), appendix tables) -------------------------------------------
    reward_terms: Literal["pycigar", "indicator"] = "pycigar"
    """'pycigar' (reward_wrappers.CentralGlobalRewardWrapper, a device mean): s_a times the L1
    size of the breakpoint change summed over the 5 breakpoints, s_0 times the L2 distance of
    the curve from its default, s_p (1 - |mean p_set / p_max|)^2. 'indicator' (the paper's
    eq. (rt) read literally): s_a per phase whose offset changed, s_0 sum |a_phi|, s_p mean
    (1 - p/p_max)^2."""
    s_u: float = 300.0
    """Weight of the worst imbalance ||vi||_inf."""
    s_y: float = 300.0
    """Weight of the worst oscillation ||vo||_inf."""
    s_a: float = 0.5
    """Weight of each phase's action change indicator."""
    s_0: float = 1.0
    """Weight of each phase's offset magnitude |a_phi|."""
    s_p: float = 1.0
    """Weight of the mean squared active-power curtailment of defending inverters."""
    failure_penalty: float = 500.0
    """Charged once on the step whose power flow fails, more than a whole undefended episode
    costs (~140 on IEEE 37), so no policy gains by ending episodes early."""

    # --- solver ------------------------------------------------------------------------
    tolerance: float = 1e-6
    """Power-flow convergence tolerance (relative voltage change)."""
    max_iterations: int = 100
    """Power-flow iteration limit; beyond it the scenario is reported non-converged."""
    extra: dict = field(default_factory=dict, compare=False, repr=False)
    """Backend-specific options passed through unchanged."""

    def __post_init__(self):
        if self.step_s < 1 or self.episode_s < 1 or self.warmup_s < 0:
            raise ValueError("step_s and episode_s must be >= 1 s and warmup_s >= 0")
        shares = list(self.train_shares) + list(self.eval_shares) + list(self.generalisation_shares)
        if self.attack_share is not None:
            shares.append(self.attack_share)
        for p in shares:
            if not (isinstance(p, (int, float)) and math.isfinite(p) and 0.0 <= p <= 0.5):
                raise ValueError(f"attack share must be in [0, 0.5], got {p!r}")
        if len(self.eta_default) != 5 or any(
            b < a for a, b in zip(self.eta_default, self.eta_default[1:], strict=False)
        ):
            raise ValueError(f"eta_default must be 5 non-decreasing breakpoints, got {self.eta_default}")
        if len(self.osc_offsets) != 5 or len(self.imb_shift) != 3:
            raise ValueError("osc_offsets needs 5 values and imb_shift 3 (phases a, b, c)")
        if self.delay_max_s < 0 or self.action_max <= 0:
            raise ValueError("delay_max_s must be >= 0 and action_max > 0")
        check_ranges(self, RANGES, what="environment option")

    @property
    def n_steps(self) -> int:
        """Agent decisions per episode."""
        return math.ceil(self.episode_s / self.step_s)

    @classmethod
    def from_overrides(cls, base: EnvConfig | None = None, **overrides) -> EnvConfig:
        """A copy of ``base`` (or the defaults) with checked ``overrides``."""
        base = base or cls()
        fields = {f.name: f for f in dataclasses.fields(cls)}
        hints = typing.get_type_hints(cls)
        for key, value in overrides.items():
            if key not in fields:
                hint = did_you_mean(key, fields)
                raise ValueError(f"unknown environment option {key!r}{hint} (known: {', '.join(sorted(fields))})")
            overrides[key] = coerce_value(key, value, hints[key])
        return dataclasses.replace(base, **overrides)
