"""The leaderboard targets of issue 3, trained for real on IEEE 37 with short (CI-sized) budgets.

Every run uses the paper's hyperparameters (``paper_config``) and only a short horizon (the
imbalance run evaluates every direction on the same 2 scenarios, ``shared_scenarios``); the
trainer's own evaluation is off (``eval_every=0``), so the trained policies never saw the
evaluation episodes. Each policy and the no-defence baseline are evaluated on the 8 fixed
evaluation scenarios (attack share 10/20/30/40 % x PyCIGAR's 2 evaluation windows) with
``evaluate(seed=TEST_EVAL_SEED)``, i.e. scenario seeds 7000..7007, which no training run drew
(training draws random 'train' scenarios from its own generator), and on the 'fresh' suite
(training-like scenarios at 25 / 35 / 45 %, seeds 32000..; called 'generalisation' before
issue 13).

Definitions (the same as ``docs/leaderboard.md``): per episode, the feeder's worst VO (VI) of
each second, i.e. the largest over all monitored nodes (three-phase buses); its *mean* or
*max* over the attack window (controlled seconds 200..700); averaged over the 8 episodes.
A cut is ``1 - policy / no defence``.

The trained runs are module-scoped fixtures shared by the tests that read them.

These targets were set on the feeder whose regulator holds still, and they run there
(``regulator="fixed"``, training, evaluation and baseline alike). On the default model, with
PyCIGAR's regulator under tap control (issue 8 item 5), the same 16-epoch budgets reached a
43.2 % VO attack-window mean cut (target 50 %) and a 24.5 % VI cut at 30 % (target 30 %), 0.7 %
over the whole evaluation set (one run each, seed 0): docs/results.md.
"""

import math

import pytest

from derbench.algos.checkpoint import load_policy
from derbench.algos.config import paper_config
from derbench.evaluation import evaluate
from derbench.leaderboard import RunRecord, no_defense, train_and_evaluate

from .conftest import TEST_EVAL_SEED

# Real training at CI-sized budgets: ~9 min quiet in all, so outside the default run.
pytestmark = pytest.mark.slow

OSC_EPOCHS = 16  # Adam-ARS, linear, 8 directions: 16 episodes an epoch
IMB_EPOCHS = 16  # Adam-ARS, MLP (16, 16), 16 directions x 2 shared scenarios: 64 episodes an epoch
PPO_EPOCHS = 16  # PPO, 8 episodes an epoch. Under PyCIGAR's device-mean VO (issue 8) PPO needs
# ~12 epochs to leave its initial policy behind on the oscillation task (8 were enough before).


FIXED = dict(regulator="fixed")


@pytest.fixture(scope="module")
def baseline():
    """``baseline(task)``: the no-defence summary on the test evaluation episodes, fixed taps."""
    cache: dict[str, dict] = {}

    def get(task: str) -> dict:
        if task not in cache:
            cache[task] = no_defense(paper_config("ars", task, env=FIXED), eval_seed=TEST_EVAL_SEED)
        return cache[task]

    return get


def _train(tmp_path_factory, algo: str, task: str, epochs: int, **overrides) -> RunRecord:
    cfg = paper_config(algo, task, epochs=epochs, eval_every=0, checkpoint_every=0, seed=0,
                       env=FIXED, **overrides)
    out = tmp_path_factory.mktemp(f"{algo}_{task}")
    return train_and_evaluate(cfg, out_dir=out, eval_seed=TEST_EVAL_SEED)


def _cut(policy: float, base: float) -> float:
    return 100.0 * (1.0 - policy / base)


@pytest.fixture(scope="module")
def adam_ars_oscillation(tmp_path_factory) -> RunRecord:
    return _train(tmp_path_factory, "adam-ars", "oscillation", OSC_EPOCHS)


@pytest.fixture(scope="module")
def adam_ars_imbalance(tmp_path_factory) -> RunRecord:
    # All 16 directions of an epoch see the same 2 scenarios (common random numbers across
    # directions). With the paper's one scenario per direction 1 of 3 seeds reached the 30 %
    # cut at 30 % in 24 epochs; with these 3 of 3 in 16 epochs (docs/results.md).
    return _train(tmp_path_factory, "adam-ars", "imbalance", IMB_EPOCHS, shared_scenarios=True,
                  scenarios_per_direction=2)


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory) -> RunRecord:
    return _train(tmp_path_factory, "ppo", "oscillation", PPO_EPOCHS)


def test_adam_ars_linear_policy_halves_the_attack_window_vo(adam_ars_oscillation, baseline):
    """Adam-ARS, linear policy, oscillation task: the attack-window VO is cut by >= 50 %.

    The statistic is the **mean over the attack window** of the feeder's worst VO (averaged
    over the 8 evaluation episodes): the oscillation energy the defence removes over the
    500 s of the attack, which is what the reward (a sum of per-step worst VO) penalises.
    The attack-window *max* is reported beside it but not asserted: it is set by the launch
    transient of the first ~50 s, before the policy's first decisions (every 30 s, then a
    0..4 s delay and the 10 s output filter of the defenders) take effect, and a CI-sized run
    cuts it by little (7 % after 16 epochs at the PyCIGAR model of issue 8; the mean: 85 %).
    """
    rec, base = adam_ars_oscillation, baseline("oscillation")
    assert rec.config["policy"] == "linear" and rec.epochs == OSC_EPOCHS
    # The zero-initialised ARS policy *is* the no-defence policy: same episodes, same numbers.
    assert math.isclose(rec.initial["reward"], base["reward"], rel_tol=1e-6)
    cut_mean = _cut(rec.final["vo_attack_mean"], base["vo_attack_mean"])
    cut_max = _cut(rec.final["vo_attack_max"], base["vo_attack_max"])
    print(f"VO attack-window cut after {rec.epochs} epochs: mean {cut_mean:.1f} %, max {cut_max:.1f} %")
    assert rec.final["converged"]
    assert cut_mean >= 50.0, f"VO attack-window mean cut {cut_mean:.1f} % < 50 % (max: {cut_max:.1f} %)"
    assert rec.final_reward > base["reward"]


@pytest.mark.xfail(reason="not reached with a CI-sized budget: the launch transient dominates the "
                   "attack-window max (7 % cut after 16 epochs, see docs/results.md)",
                   strict=True)
def test_adam_ars_linear_policy_halves_the_attack_window_vo_max(adam_ars_oscillation, baseline):
    """The same >= 50 % cut for the attack-window **max** of the worst VO: a known shortfall
    at this budget, kept as a strict xfail so that it shows when it is met."""
    rec, base = adam_ars_oscillation, baseline("oscillation")
    assert _cut(rec.final["vo_attack_max"], base["vo_attack_max"]) >= 50.0


@pytest.fixture(scope="module")
def imbalance_at_30(adam_ars_imbalance):
    """No defence and the trained MLP on the 8 evaluation episodes with every share at 30 %."""
    policy, _ = load_policy(f"{adam_ars_imbalance.out_dir}/policy.pt")
    return {
        name: evaluate(pol, feeder="ieee37", task="imbalance", episodes=8, seed=TEST_EVAL_SEED,
                       attack_share=0.3, **FIXED).summary
        for name, pol in (("none", None), ("policy", policy))
    }


def test_adam_ars_mlp_policy_lowers_the_attack_window_vi_at_30_percent(adam_ars_imbalance, imbalance_at_30):
    """Adam-ARS, MLP (16, 16) policy, imbalance task (paper hyperparameters, shared scenarios):
    at the paper's 30 % attack (its Figs. 8-9 and its claim "from 3 % to less than 1 %"), the
    attack-window VI is cut by >= 30 % (seed 0 at the PyCIGAR model of issue 8: 56 %).

    Episodes: the 8 evaluation episodes (both evaluation profile windows) with every share set
    to 30 %. The statistic is the **mean over the attack window** of the feeder's worst VI,
    averaged over the episodes. The max over the window is printed, not asserted: it is set by
    the launch transient (the attacked parts move within ~10 s, the policy answers at its next
    30 s decision), which the short-budget policy even overshoots.
    """
    rec, s = adam_ars_imbalance, imbalance_at_30
    assert rec.config["policy"] == "mlp" and rec.epochs == IMB_EPOCHS and rec.final["converged"]
    cut_mean = _cut(s["policy"]["vi_attack_mean"], s["none"]["vi_attack_mean"])
    cut_max = _cut(s["policy"]["vi_attack_max"], s["none"]["vi_attack_max"])
    print(f"30 % attack, VI attack-window cut after {rec.epochs} epochs: mean {cut_mean:.1f} % "
          f"({100 * s['none']['vi_attack_mean']:.2f} -> {100 * s['policy']['vi_attack_mean']:.2f} %), "
          f"max {cut_max:.1f} %")
    assert cut_mean >= 30.0, f"VI attack-window mean cut {cut_mean:.1f} % < 30 % (max: {cut_max:.1f} %)"


def test_adam_ars_mlp_policy_lowers_the_attack_window_vi_on_the_whole_evaluation_set(
    adam_ars_imbalance, baseline
):
    """The same >= 30 % cut of the attack-window mean VI on the whole evaluation set (shares
    10/20/30/40 %). Met at this budget (seed 0: 36 %; before issue 8's model: 32, 33, 28 % for
    seeds 0..2): the short-budget MLP answers the strong attacks best."""
    rec, base = adam_ars_imbalance, baseline("imbalance")
    assert math.isclose(rec.initial["reward"], base["reward"], rel_tol=1e-6)
    cut_mean = _cut(rec.final["vi_attack_mean"], base["vi_attack_mean"])
    cut_max = _cut(rec.final["vi_attack_max"], base["vi_attack_max"])
    print(f"evaluation set, VI attack-window cut: mean {cut_mean:.1f} %, max {cut_max:.1f} %")
    assert cut_mean >= 30.0, f"VI attack-window mean cut {cut_mean:.1f} % < 30 % (max: {cut_max:.1f} %)"
    assert rec.final_reward > base["reward"]


@pytest.mark.parametrize("run", ["adam_ars_oscillation", "adam_ars_imbalance"])
def test_adam_ars_beats_no_defence_on_the_generalisation_scenarios(run, request, baseline):
    """Fresh training-like scenarios (random window, load, PV, regulator) at the shares 25 / 35
    / 45 % that the evaluation set lacks, seeds no training drew (issue 8): the short-budget
    Adam-ARS policy earns more reward than no defence and cuts the attack-window mean of the
    attacked quantity."""
    rec = request.getfixturevalue(run)
    task = rec.task
    gen, base = rec.suites["fresh"], baseline(task)["suites"]["fresh"]
    # the zero-initialised policy is no defence on these episodes too
    assert math.isclose(rec.initial_suites["fresh"]["reward"], base["reward"], rel_tol=1e-6)
    key = "vo_attack_mean" if task == "oscillation" else "vi_attack_mean"
    cut = _cut(gen[key], base[key])
    print(f"{task}: generalisation reward {base['reward']:.1f} -> {gen['reward']:.1f}, {key} cut {cut:.1f} %")
    assert gen["converged"] and gen["reward"] > base["reward"]
    assert cut > 10.0


def test_ppo_trains_end_to_end_and_beats_its_initial_policy(ppo_run, tmp_path):
    """PPO: a full run (collector, GAE, clipped loss, checkpoints, policy file) whose final
    deterministic policy has a better evaluation reward than its own initial policy."""
    rec = ppo_run
    assert rec.epochs == PPO_EPOCHS and rec.env_steps == PPO_EPOCHS * 8 * 24
    module, meta = load_policy(
        f"{rec.out_dir}/policy.pt", expect_obs_dim=9, expect_task="oscillation", expect_feeder="ieee37"
    )
    assert meta["algo"] == "ppo" and meta["epoch"] == PPO_EPOCHS
    # The saved policy file reproduces the run's final evaluation (scored on the reference engine).
    again = evaluate(module, feeder="ieee37", task="oscillation", episodes=8, seed=TEST_EVAL_SEED,
                     backend=rec.extra["score_backend"], **FIXED)
    assert math.isclose(again.summary["reward"], rec.final_reward, rel_tol=1e-5)
    print(f"PPO eval reward: initial {rec.initial['reward']:.1f} -> final {rec.final_reward:.1f}")
    assert rec.final_reward > rec.initial["reward"]


@pytest.mark.slow
def test_adam_ars_mitigates_the_oscillation_attack_by_80_percent(tmp_path_factory, baseline):
    """The performance target's quality bar (docs/performance.md): a >= 80 % cut of the
    attack-window mean VO. With one scenario per direction the cut hovers at 78-82 % from
    epoch 28 on; two scenarios per direction (32 episodes an epoch) make it robust: 40 epochs,
    ~2.5 min of training on 2 cores (slow)."""
    rec = _train(tmp_path_factory, "adam-ars", "oscillation", 40, scenarios_per_direction=2)
    base = baseline("oscillation")
    cut_mean = _cut(rec.final["vo_attack_mean"], base["vo_attack_mean"])
    print(f"VO attack-window mean cut after 40 epochs: {cut_mean:.1f} % ({rec.train_wall_s:.0f} s training)")
    assert cut_mean >= 80.0


def test_adam_ars_beats_no_defence_on_the_generalisation_scenarios_at_the_default_model(tmp_path_factory):
    """The same on the default model, PyCIGAR's regulator under tap control (sensed phase
    drawn per scenario; the generalisation scenarios draw it too): the short-budget linear
    Adam-ARS oscillation policy earns more reward than no defence there and cuts the VO."""
    cfg = paper_config("adam-ars", "oscillation", epochs=OSC_EPOCHS, eval_every=0, checkpoint_every=0, seed=0)
    assert "regulator" not in cfg.env
    rec = train_and_evaluate(cfg, out_dir=tmp_path_factory.mktemp("default_model"), eval_seed=TEST_EVAL_SEED)
    base = no_defense(cfg, eval_seed=TEST_EVAL_SEED)["suites"]["fresh"]
    gen = rec.suites["fresh"]
    assert math.isclose(rec.initial_suites["fresh"]["reward"], base["reward"], rel_tol=1e-6)
    cut = _cut(gen["vo_attack_mean"], base["vo_attack_mean"])
    print(f"default model: generalisation reward {base['reward']:.1f} -> {gen['reward']:.1f}, VO cut {cut:.1f} %")
    assert gen["converged"] and gen["reward"] > base["reward"] and cut > 10.0
