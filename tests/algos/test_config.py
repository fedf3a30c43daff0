import tomllib
from pathlib import Path

import pytest

from derbench.algos.config import (
    ALGOS,
    TASKS,
    AdamARSConfig,
    ARSConfig,
    PPOConfig,
    apply_overrides,
    config_class,
    from_dict,
    load_toml,
    paper_config,
    to_toml,
)

RECIPES = Path(__file__).resolve().parents[2] / "recipes" / "configs"


class TestPaperValues:
    def test_oscillation(self):
        for algo in ("adam-ars", "ars"):
            cfg = paper_config(algo, "oscillation")
            assert (cfg.policy, cfg.step_size, cfg.noise, cfg.directions) == (
                "linear",
                3e-3,
                1e-2,
                8,
            )

    def test_imbalance(self):
        adam, ars = paper_config("adam-ars", "imbalance"), paper_config("ars", "imbalance")
        for cfg in (adam, ars):
            assert (cfg.policy, cfg.hidden, cfg.activation, cfg.noise, cfg.directions) == (
                "mlp",
                (16, 16),
                "tanh",
                3e-2,
                16,
            )
        assert adam.step_size == 5e-2 and ars.step_size == 1e-2
        assert (adam.adam_beta1, adam.adam_beta2, adam.adam_eps) == (0.9, 0.999, 1e-8)
        assert adam.optimizer == "adam" and ars.optimizer == "sgd"

    def test_ppo(self):
        for task in TASKS:
            cfg = paper_config("ppo", task)
            assert (
                cfg.lr,
                cfg.gamma,
                cfg.lmbda,
                cfg.clip_epsilon,
                cfg.episodes_per_epoch,
                cfg.hidden,
            ) == (1e-3, 0.5, 0.95, 0.1, 8, (16, 16))

    @pytest.mark.parametrize("task", TASKS)
    @pytest.mark.parametrize("algo", sorted(ALGOS))
    def test_recipe_config_files_hold_the_same_values(self, task, algo):
        data = tomllib.loads((RECIPES / f"{task}.toml").read_text())
        assert from_dict(config_class(algo), data[algo]) == paper_config(algo, task)


class TestOverrides:
    def test_typed_parsing(self):
        cfg = apply_overrides(
            paper_config("adam-ars", "imbalance"),
            [
                "directions=32",
                "top_directions=none",
                "hidden=32,8",
                "normalize_states=false",
                "noise=0.05",
                "policy=linear",
                "feeder=ieee13",
            ],
        )
        assert cfg.directions == 32 and cfg.top_directions is None and cfg.hidden == (32, 8)
        assert cfg.normalize_states is False and cfg.noise == 0.05 and cfg.policy == "linear"
        assert cfg.feeder == "ieee13"
        assert isinstance(cfg, AdamARSConfig)

    def test_unknown_field_suggests_the_close_name(self):
        with pytest.raises(
            ValueError, match="unknown config field 'direction'.*did you mean 'directions'"
        ):
            apply_overrides(ARSConfig(), ["direction=4"])
        with pytest.raises(ValueError, match="unknown config field 'lr'"):
            apply_overrides(ARSConfig(), ["lr=0.1"])  # a PPO field is not an ARS field

    @pytest.mark.parametrize(
        "text,match",
        [
            ("directions=1.5", "expects int"),
            ("step_size=fast", "expects float"),
            ("normalize_states=maybe", "expects bool"),
            ("policy=conv", "'linear' | 'mlp'"),
            ("hidden=a,b", "expects int"),
            ("directions", "field=value"),
            ("epochs=0", "epochs must be positive"),
            ("directions=-3", "directions must be positive"),
            ("top_directions=9", "top_directions must be in 1..directions=8"),
            ("task=voltage", "oscillation"),
        ],
    )
    def test_bad_values(self, text, match):
        with pytest.raises(ValueError, match=match):
            apply_overrides(paper_config("ars", "oscillation"), [text])

    def test_from_dict_type_checks(self):
        with pytest.raises(ValueError, match="'directions' expects int"):
            from_dict(ARSConfig, {"directions": "8"})
        with pytest.raises(ValueError, match="'directions' expects int"):
            from_dict(ARSConfig, {"directions": True})
        with pytest.raises(ValueError, match="'normalize_states' expects bool"):
            from_dict(ARSConfig, {"normalize_states": 1})
        assert from_dict(ARSConfig, {"noise": 1}).noise == 1.0  # an int is a valid float
        with pytest.raises(ValueError, match="config is for algorithm 'ppo'"):
            from_dict(ARSConfig, {"algo": "ppo"})
        with pytest.raises(ValueError, match="expects float"):
            PPOConfig(lr="big")

    def test_unknown_algorithm(self):
        with pytest.raises(ValueError, match="unknown algorithm 'sac'"):
            config_class("sac")
        with pytest.raises(ValueError, match="unknown algorithm"):
            paper_config("dqn", "oscillation")
        with pytest.raises(ValueError, match="unknown task"):
            paper_config("ars", "frequency")


class TestToml:
    @pytest.mark.parametrize("algo", sorted(ALGOS))
    def test_round_trip(self, tmp_path, algo):
        cfg = apply_overrides(paper_config(algo, "imbalance"), {"seed": 3, "attack_share": 0.3})
        path = tmp_path / "config.toml"
        path.write_text(to_toml(cfg))
        assert load_toml(path) == cfg

    def test_invalid_toml(self, tmp_path):
        path = tmp_path / "bad.toml"
        path.write_text("directions = = 3")
        with pytest.raises(ValueError, match="not valid TOML"):
            load_toml(path)


def test_named_configurations_paper_and_derbench():
    from derbench.algos.config import paper_config, preset_config, preset_overrides

    assert preset_config("paper", "adam-ars", "imbalance") == paper_config("adam-ars", "imbalance")
    imb = preset_config("derbench", "adam-ars", "imbalance", seed=3)
    assert (imb.shared_scenarios, imb.scenarios_per_direction, imb.squash, imb.seed) == (True, 2, "tanh", 3)
    assert (imb.step_size, imb.noise, imb.directions) == (5e-2, 3e-2, 16)  # the paper's otherwise
    # derbench keeps the paper's setting where it found nothing better
    assert preset_overrides("derbench", "adam-ars", "oscillation") == {}
    with pytest.raises(ValueError, match="unknown configuration 'mine'"):
        preset_config("mine", "adam-ars", "imbalance")
