"""Adaptive exploration noise (ARS ``noise_adapt = "snes"``): the rule, the hook, resume, config."""

import math
from functools import partial

import pytest
import torch

from derbench.algos.checkpoint import load_checkpoint, load_file
from derbench.algos.config import apply_overrides, paper_config, run_identity, to_dict, to_toml
from derbench.algos.noise import (
    snes_default_lr,
    snes_noise_gradient,
    snes_noise_update,
    snes_utilities,
)
from derbench.algos.run import make_trainer, train
from derbench.errors import DerbenchError

from ._standin import make_lqr_env

D = 27  # a 9 x 3 linear policy


def _deltas(n=8, d=D, seed=0):
    return torch.randn(n, d, generator=torch.Generator().manual_seed(seed))


def _update(noise, rp, rm, deltas, **kw):
    kw = {"noise_min": 1e-3, "noise_max": 1e-1, **kw}
    return snes_noise_update(noise, rp, rm, deltas, **kw)


class TestRule:
    def test_utilities(self):
        u = snes_utilities(16)
        assert u.sum().abs() < 1e-12 and torch.all(u[:-1] >= u[1:])
        assert u[0] > 0 > u[-1]
        assert snes_default_lr(27) == pytest.approx((3 + math.log(27)) / (5 * math.sqrt(27)))

    def test_sign(self):
        """Rewards that favour far-out members grow nu; favouring near ones shrinks it."""
        deltas = _deltas()
        far = (deltas**2).sum(1)
        up, info = _update(0.01, far, far, deltas)
        assert info["grad"] > 0 and up > 0.01
        down, info = _update(0.01, -far, -far, deltas)
        assert info["grad"] < 0 and down < 0.01
        # one step's factor is exp(lr / 2 * G), |G| <= max |s|^2 / d + 1
        assert up == pytest.approx(0.01 * math.exp(snes_default_lr(D) / 2 * snes_noise_gradient(far, far, deltas)))

    def test_equal_rewards_keep_nu(self):
        deltas = _deltas()
        new, info = _update(0.01, torch.zeros(8), torch.zeros(8), deltas)
        assert new == 0.01 and info["grad"] == 0.0 and info["skipped"] == 0.0
        # tied members share their ranks' mean utility: swapping two tied rewards changes nothing
        rp, rm = torch.tensor([3.0, 1, 1, 0, 2, 5, 1, 4]), torch.tensor([0.0, 1, 2, 3, 4, 5, 6, 7])
        g = _update(0.01, rp, rm, deltas)[1]["grad"]
        rp2 = rp.clone()
        rp2[[1, 2]] = rp2[[2, 1]]
        deltas2 = deltas.clone()
        deltas2[[1, 2]] = deltas2[[2, 1]]
        assert _update(0.01, rp2, rm, deltas2)[1]["grad"] == pytest.approx(g)

    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_non_finite_rewards_keep_nu(self, bad):
        deltas = _deltas()
        rp = torch.arange(8.0)
        rp[3] = bad
        new, info = _update(0.02, rp, torch.zeros(8), deltas)
        assert new == 0.02 and info["skipped"] == 1.0 and math.isnan(info["grad"])

    def test_huge_rewards_and_bounds(self):
        """Ranks only: huge rewards give the same step; many steps stop at the bounds."""
        deltas = _deltas()
        far = (deltas**2).sum(1)
        assert _update(0.01, far * 1e30, far * 1e30, deltas) == _update(0.01, far, far, deltas)
        nu_up = nu_down = 0.01
        for j in range(100):
            d = _deltas(seed=j)
            r = (d**2).sum(1)
            nu_up = _update(nu_up, r * 1e30, r * 1e30, d, lr=50.0)[0]
            nu_down = _update(nu_down, -r, -r, d, lr=50.0)[0]
            assert math.isfinite(nu_up) and math.isfinite(nu_down) and nu_down > 0
        assert nu_up == 1e-1 and nu_down == 1e-3

    def test_always_positive_and_finite(self):
        gen = torch.Generator().manual_seed(1)
        nu = 0.01
        for _ in range(200):
            d = torch.randn(4, 5, generator=gen)
            r = torch.randn(8, generator=gen) * 10 ** float(torch.randint(-30, 30, (1,), generator=gen))
            nu, _ = snes_noise_update(nu, r[:4], r[4:], d, noise_min=1e-6, noise_max=1.0, lr=5.0)
            assert 1e-6 <= nu <= 1.0 and math.isfinite(nu)


# ---------------------------------------------------------------- config
def _cfg(**kw):
    return paper_config("ars", "imbalance", **{"epochs": 4, "env": {"episode_s": 120}, "eval_every": 0, **kw})


class TestConfig:
    def test_defaults_leave_old_configs_alone(self):
        cfg = paper_config("adam-ars", "oscillation", seed=100, backend="opendss")  # (the default engine then)
        assert cfg.noise_adapt == "none" and "noise_adapt" not in to_dict(cfg)
        assert "noise" in to_toml(cfg) and "noise_adapt" not in to_toml(cfg)
        # the digest of this config before the noise_adapt fields existed
        assert run_identity(cfg)["config_sha256"] == (
            "fe8e915ca31d97bf60306c891956d182e07f26d6f9f4b1efc7802ea5eab5c689"
        )
        snes = apply_overrides(cfg, ["noise_adapt=snes"])
        assert to_dict(snes)["noise_adapt"] == "snes"
        assert run_identity(snes)["config_sha256"] != run_identity(cfg)["config_sha256"]
        assert snes.noise_bounds == (cfg.noise / 10, cfg.noise * 10)

    @pytest.mark.parametrize(
        ("overrides", "match"),
        [
            (["noise_adapt=cma"], "noise_adapt"),
            (["noise_lr=0.1"], "only apply with noise_adapt = 'snes'"),
            (["noise_max=1.0"], "only apply with noise_adapt = 'snes'"),
            (["noise_adapt=snes", "noise_lr=0"], "noise_lr"),
            (["noise_adapt=snes", "noise_lr=-1"], "noise_lr"),
            (["noise_adapt=snes", "noise_min=0"], "noise_min"),
            (["noise_adapt=snes", "noise_min=0.5"], "noise_min <= noise <= noise_max"),
            (["noise_adapt=snes", "noise_max=0.001"], "noise_min <= noise <= noise_max"),
            (["noise_adapt=snes", "noise_lr=inf"], "noise_lr"),
        ],
    )
    def test_bad_values(self, overrides, match):
        with pytest.raises(DerbenchError, match=match):
            apply_overrides(_cfg(), overrides)


# ---------------------------------------------------------------- training
FACTORY = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=4, action_bound=0.1)


def _flat(obj, prefix=""):
    """``{path: leaf}`` of nested dicts / lists (tensors and numbers)."""
    if isinstance(obj, dict):
        return {k: v for key, val in obj.items() for k, v in _flat(val, f"{prefix}/{key}").items()}
    if isinstance(obj, list | tuple):
        return {k: v for i, val in enumerate(obj) for k, v in _flat(val, f"{prefix}/{i}").items()}
    return {prefix: obj}


def _same(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    # the metrics rows a checkpoint carries keep their wall-time cells (time/...): not compared
    timed = {k.rsplit("/metrics_columns/", 1)[0] + f"/metrics_rows/{{}}/{k.rsplit('/', 1)[1]}"
             for k, v in fa.items() if "/metrics_columns/" in k and str(v).startswith("time/")}
    skip = {t.format(i) for t in timed for i in range(len(fa))}
    for k in fa:
        if isinstance(fa[k], torch.Tensor):
            assert torch.equal(fa[k], fb[k]), k
        elif k not in skip and not any(w in k for w in ("time", "wall", "digest", "sha256")):
            assert fa[k] == fb[k] or (fa[k] != fa[k] and fb[k] != fb[k]), k


def test_none_registers_nothing_and_pinned_snes_is_the_same_run():
    """``none`` adds no hook; ``snes`` with nu pinned (noise_min = noise_max = noise) trains
    the same policy bit for bit, so the hook touches nothing but nu."""
    base = make_trainer(_cfg(), FACTORY)
    assert "noise" not in base._modules
    pinned = make_trainer(_cfg(noise_adapt="snes", noise_min=0.03, noise_max=0.03), FACTORY)
    assert pinned.collector.noise == base.collector.noise == 0.03
    for _ in range(3):
        m0, m1 = base.step(), pinned.step()
    assert "train/noise" not in m0 and m1["train/noise"] == 0.03
    for a, b in zip(base.policy.state_dict().values(), pinned.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_adaptive_resume_is_bitwise(tmp_path):
    """An adaptive run stopped after 2 epochs and resumed equals the uninterrupted one: nu is
    in the checkpoint (the hook's state), metrics.csv and policy.pt match bit for bit."""
    cfg = _cfg(noise_adapt="snes", noise_lr=2.0, epochs=4)
    full, part = tmp_path / "full", tmp_path / "part"
    train(cfg, out_dir=full, env_factory=FACTORY, progress=False)
    train(apply_overrides(cfg, {"epochs": 2}), out_dir=part, env_factory=FACTORY, progress=False)
    mid = [v for k, v in _flat(load_checkpoint(part / "checkpoint.pt")).items() if k.endswith("noise/noise")]
    train(cfg, out_dir=part, env_factory=FACTORY, progress=False, resume=True)
    head, *rows = (full / "metrics.csv").read_text().splitlines()
    assert [head, *map(_no_time, rows)] == [
        line if i == 0 else _no_time(line)
        for i, line in enumerate((part / "metrics.csv").read_text().splitlines())
    ]
    noise = [float(r.split(",")[head.split(",").index("train/noise")]) for r in rows]
    assert noise[0] == 0.03 and len(set(noise)) == 4 and all(0.003 <= n <= 0.3 for n in noise)
    assert mid == [noise[2]]  # the checkpoint after epoch 2 holds the nu of epoch 3
    _same(load_file(full / "policy.pt"), load_file(part / "policy.pt"))
    _same(load_checkpoint(full / "checkpoint.pt"), load_checkpoint(part / "checkpoint.pt"))


def _no_time(row):
    cells = row.split(",")
    return [c for i, c in enumerate(cells) if i != 5]  # time/epoch_s (METRIC_COLUMNS[5])


# policy.pt's content digest (config metadata + tensors) and metrics.csv without its timings, of
# these runs at HEAD d605fe8, before noise_adapt existed: "none" must leave them bit for bit
_OLD_RUNS = {
    "ars": ("3b005509cc5f07e32ab46b7436fcc00cb74d18f71889f872f0b6d9862723adea",
            "b635c87095d7c8561cbd949d10aad086ae85055e5495bf043c7b329a5beaad0f"),
    "adam-ars": ("80ce22bd7a8d796933b84371d4ec0bf2a298338bf92ce4118ab67168ca451f0f",
                 "7cf0e1905f5bd94160586c058d4265c52a1a76f9f82549fefddee917c4b43546"),
}


@pytest.mark.parametrize("algo", sorted(_OLD_RUNS))
def test_none_is_bitwise_the_run_before_noise_adapt(tmp_path, algo):
    import hashlib

    cfg = paper_config(algo, "imbalance", epochs=4, env={"episode_s": 120}, eval_every=0,
                       backend="opendss")  # (the default engine then: policy.pt names it)
    train(cfg, out_dir=tmp_path, env_factory=FACTORY, progress=False)
    rows = [",".join(_no_time(line)) for line in (tmp_path / "metrics.csv").read_text().splitlines()]
    assert (load_file(tmp_path / "policy.pt")["sha256"],
            hashlib.sha256("\n".join(rows).encode()).hexdigest()) == _OLD_RUNS[algo]


def test_snes_on_the_ieee37_feeder():
    """Two adaptive Adam-ARS iterations on the real feeder env: nu moves, stays in its bounds."""
    cfg = paper_config("adam-ars", "oscillation", directions=2, top_directions=1, backend="torch",
                       env={"episode_s": 60}, noise_adapt="snes", noise_lr=5.0)
    from derbench.algos.run import feeder_env_factory

    algo = make_trainer(cfg, feeder_env_factory(cfg))
    seen = [algo.step()["train/noise"] for _ in range(2)] + [algo.collector.noise]
    assert seen[0] == 0.01 and len(set(seen)) > 1
    assert all(math.isfinite(n) and 1e-3 <= n <= 1e-1 for n in seen)
