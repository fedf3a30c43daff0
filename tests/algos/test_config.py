import dataclasses

import pytest

from derbench.algos.config import (
    ALGOS,
    CONFIG_DIR,
    TASKS,
    AdamARSConfig,
    ARSConfig,
    PPOConfig,
    apply_overrides,
    config_class,
    from_dict,
    load_toml,
    paper_config,
    read_toml,
    run_identity,
    to_toml,
)
from derbench.envs.config import EnvConfig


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
    def test_paper_config_reads_the_package_tables(self, task, algo):
        table = read_toml(CONFIG_DIR / f"{task}.toml")[algo]
        names = {f.name for f in dataclasses.fields(config_class(algo))}
        assert set(table) <= names, f"[{algo}] of {task}.toml: unknown fields {set(table) - names}"
        cfg = paper_config(algo, task)
        assert cfg.task == task
        for key, value in table.items():
            got = getattr(cfg, key)
            assert (list(got) if isinstance(got, tuple) else got) == value, key

    def test_the_tables_are_package_data(self):
        from importlib.resources import files

        for name in (*TASKS, "derbench"):
            assert (files("derbench") / "configs" / f"{name}.toml").is_file()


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
        with pytest.raises(ValueError, match=r"unknown algorithm 'dqn': expected one of \['adam-ars', 'ars', 'ppo', 'sac'\]"):
            config_class("dqn")
        with pytest.raises(ValueError, match="unknown algorithm"):
            paper_config("dqn", "oscillation")
        with pytest.raises(ValueError, match="unknown task"):
            paper_config("ars", "frequency")


class TestToml:
    @pytest.mark.parametrize("algo", sorted(ALGOS))
    def test_round_trip(self, tmp_path, algo):
        cfg = apply_overrides(paper_config(algo, "imbalance"), {"seed": 3, "env.attack_share": 0.3})
        path = tmp_path / "config.toml"
        path.write_text(to_toml(cfg))
        assert load_toml(path) == cfg
        assert to_toml(load_toml(path)) == path.read_text()  # a run's config.toml, exactly

    def test_env_table(self, tmp_path):
        path = tmp_path / "config.toml"
        path.write_text('algo = "ars"\ntask = "imbalance"\n\n[env]\ns_u = 0.5\nosc_offsets = [0, 0, 0, 0, 0]\n')
        cfg = load_toml(path)
        assert cfg.env == {"osc_offsets": (0.0,) * 5, "s_u": 0.5}
        assert "[env]\nosc_offsets = [0.0, 0.0, 0.0, 0.0, 0.0]\ns_u = 0.5\n" in to_toml(cfg)
        assert "[env]" not in to_toml(paper_config("ars", "imbalance"))  # no env fields: no table

    def test_a_config_file_from_before_the_env_table_is_the_same_run(self, tmp_path):
        path = tmp_path / "config.toml"
        old = to_toml(paper_config("ars", "imbalance", backend="opendss")).replace("backend", "episode_steps = 24\nbackend")
        path.write_text(old.replace("seed = 0", 'seed = 0\nattack_share = 0.3\nregulator = "fixed"'))
        cfg = load_toml(path)
        assert cfg == paper_config("ars", "imbalance", backend="opendss", env={"attack_share": 0.3, "regulator": "fixed"})
        assert run_identity(cfg)["config_sha256"].startswith("f83d60922086f1c0")  # its old digest
        path.write_text(old.replace("episode_steps = 24", "episode_steps = 3"))
        with pytest.raises(ValueError, match="episode_steps = 3 is no longer a field.*env.episode_s"):
            load_toml(path)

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


class TestEnvFields:
    def test_cli_form(self):
        cfg = apply_overrides(paper_config("ars", "oscillation"),
                              ["env.s_u=0.5", "env.attack_share=0.3", "env.regulator=fixed"])
        assert cfg.env == {"attack_share": 0.3, "regulator": "fixed", "s_u": 0.5}
        assert cfg.env_overrides() == cfg.env
        # later overrides add to the config's env fields
        cfg = apply_overrides(cfg, ["env.s_u=2", "env.imb_shift=0.1,0,-0.1"])
        assert cfg.env["s_u"] == 2.0 and cfg.env["attack_share"] == 0.3
        assert cfg.env["imb_shift"] == (0.1, 0.0, -0.1)
        assert apply_overrides(cfg, {"env": {"s_u": 1}}).env["s_u"] == 1.0
        # a None that is EnvConfig's default sets nothing
        assert "attack_share" not in apply_overrides(cfg, ["env.attack_share=none"]).env

    def test_episode_steps_is_derived_from_the_env(self):
        assert paper_config("ars", "oscillation").episode_steps == EnvConfig().n_steps == 24
        cfg = apply_overrides(paper_config("ppo", "imbalance"), ["env.episode_s=600"])
        assert cfg.episode_steps == 20
        assert paper_config("ars", "imbalance", env={"episode_s": 90, "step_s": 20}).episode_steps == 5
        with pytest.raises(ValueError, match="episode_steps is derived from the env.*env.episode_s"):
            apply_overrides(cfg, ["episode_steps=3"])
        with pytest.raises(ValueError, match="episode_steps is derived"):
            paper_config("ars", "imbalance", episode_steps=3)

    @pytest.mark.parametrize(
        "override,match",
        [
            ("env.s_uu=1", "unknown env field 's_uu'; did you mean 'env.s_u'"),
            ("env.extra=1", "env.extra cannot be set in a training config"),
            ("env.scenarios=eval", "env.scenarios cannot be set.*the run picks them"),
            ("env.s_u=big", "'env.s_u' expects float"),
            ("env.s_u=-1", "s_u must be >= 0"),
            ("env.attack_share=0.7", r"in \[0, 0.5\]"),
            ("env.regulator=floating", "'control' | 'fixed'"),
            ("env.step_s=0", "step_s"),
            ("env.osc_w_out=none", "cannot be written"),
            ("s_u=0.5", "'s_u' is an env field: set it as env.s_u"),
            ("attack_share=0.3", "env.attack_share"),
            ("env=3", "env.<field>=value"),
        ],
    )
    def test_bad_env_fields(self, override, match):
        with pytest.raises(ValueError, match=match):
            apply_overrides(paper_config("ars", "oscillation"), [override])

    def test_bad_env_tables(self):
        with pytest.raises(ValueError, match="unknown env field 'sensin'; did you mean 'env.sensing'"):
            from_dict(ARSConfig, {"env": {"sensin": "ll"}})
        with pytest.raises(ValueError, match="'env' expects dict"):
            from_dict(ARSConfig, {"env": [1, 2]})
        with pytest.raises(ValueError, match="expects int"):
            from_dict(ARSConfig, {"env": {"step_s": 2.5}})

    def test_digest_covers_env_and_keeps_the_old_one_without_it(self):
        base = paper_config("ars", "imbalance", backend="opendss")  # (the default engine then)
        assert run_identity(base)["config_sha256"] != run_identity(
            paper_config("ars", "imbalance", backend="opendss", env={"s_u": 1.0}))["config_sha256"]
        # the digest of the paper's ARS imbalance config before the env table existed
        assert run_identity(base)["config_sha256"].startswith("63bd53e118bd1867")
        fixed = paper_config("ars", "imbalance", backend="opendss", env={"attack_share": 0.3, "regulator": "fixed"})
        assert run_identity(fixed)["config_sha256"].startswith("f83d60922086f1c0")
