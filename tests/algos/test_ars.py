import pytest
import torch
from torch.nn.utils import parameters_to_vector

from derbench.algos.ars import (
    ARSLoss,
    ars_gradient,
    direction_seed,
    sample_directions,
    top_directions,
)
from derbench.algos.config import ARSConfig
from derbench.algos.policies import make_policy, policy_arch, to_module
from derbench.algos.population import PopulationCollector
from derbench.errors import DerbenchError
from derbench.rollout import evaluate_policy

from ._standin import BanditEnv, ContextBanditEnv, LQREnv, steps, trainer_on


class TestDirections:
    def test_a_direction_depends_only_on_seed_and_index(self):
        full = sample_directions(7, range(8), 20)
        torch.testing.assert_close(sample_directions(7, [5], 20)[0], full[5])
        torch.testing.assert_close(sample_directions(7, [5, 2], 20), full[[5, 2]])
        assert not torch.allclose(sample_directions(8, [5], 20), full[5:6])
        assert direction_seed(7, 5) != direction_seed(7, 6) != direction_seed(8, 5)

    def test_directions_are_standard_normal(self):
        d = sample_directions(0, range(200), 50)
        assert abs(d.mean().item()) < 0.02
        assert abs(d.std().item() - 1.0) < 0.02


class TestGradient:
    def test_top_b_selection_uses_max_of_the_pair(self):
        r_plus = torch.tensor([1.0, 5.0, 0.0, 2.0])
        r_minus = torch.tensor([4.0, 0.0, 3.0, 2.5])
        # max per direction: 4, 5, 3, 2.5
        assert top_directions(r_plus, r_minus, 2).tolist() == [1, 0]
        assert top_directions(r_plus, r_minus, 3).tolist() == [1, 0, 2]

    def test_gradient_matches_hand_computation_and_scales_by_reward_std(self):
        r_plus = torch.tensor([1.0, 5.0, 0.0, 2.0])
        r_minus = torch.tensor([4.0, 0.0, 3.0, 2.5])
        deltas = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, -1.0]])
        g, info = ars_gradient(r_plus, r_minus, deltas, b=2)
        used = torch.tensor([5.0, 1.0, 0.0, 4.0])  # r+ and r- of directions 1 and 0
        sigma = used.std(correction=0)
        expected = ((5.0 - 0.0) * deltas[1] + (1.0 - 4.0) * deltas[0]) / (2 * sigma)
        torch.testing.assert_close(g, expected)
        assert info["sigma_r"] == pytest.approx(float(sigma))
        # A direction outside the top b does not change the step ...
        g2, _ = ars_gradient(
            r_plus, r_minus.clone().index_fill_(0, torch.tensor([3]), -100.0), deltas, b=2
        )
        torch.testing.assert_close(g2, g)
        # ... and scaling all rewards leaves the step unchanged (sigma_R normalisation).
        g3, _ = ars_gradient(10 * r_plus, 10 * r_minus, deltas, b=2)
        torch.testing.assert_close(g3, g)

    def test_equal_rewards_give_a_zero_step(self):
        r = torch.ones(3)
        g, info = ars_gradient(r, r.clone(), torch.randn(3, 4), b=3)
        assert info["sigma_r"] == 0.0
        assert torch.all(g == 0)

    def test_bad_b(self):
        r = torch.zeros(3)
        with pytest.raises(ValueError, match="1 <= b <= N"):
            top_directions(r, r, 4)
        with pytest.raises(ValueError, match="1 <= b <= N"):
            top_directions(r, r, 0)


def _hand_rewards(env, theta, deltas, nu):
    """r+ and r- of theta +- nu delta_k on the bandit: a = M x (clipped), r = -||a - t||^2."""
    out = []
    for sign in (1.0, -1.0):
        m = (theta + sign * nu * deltas).reshape(-1, 3, 2)
        a = (m @ env.obs).clamp(-10, 10)
        out.append(-((a - env.target) ** 2).sum(-1))
    return out


class TestUpdate:
    N, B, NU, ALPHA, SEED = 3, 2, 0.1, 0.05, 11

    def _ars(self, optimizer):
        env = BanditEnv(batch_size=(2 * self.N,))
        ars = trainer_on(
            env,
            "adam-ars" if optimizer == "adam" else "ars",
            directions=self.N,
            top_directions=self.B,
            noise=self.NU,
            step_size=self.ALPHA,
            squash="clip",
            normalize_states=False,
            env=steps(1),
            seed=self.SEED,
        )
        return env, ars

    def _hand_g(self, env, theta, iteration):
        deltas = sample_directions(
            self.SEED, range(iteration * self.N, (iteration + 1) * self.N), 6
        )
        r_plus, r_minus = _hand_rewards(env, theta, deltas, self.NU)
        idx = torch.topk(torch.maximum(r_plus, r_minus), self.B).indices
        sigma = torch.cat([r_plus[idx], r_minus[idx]]).std(correction=0)
        return ((r_plus[idx] - r_minus[idx]) @ deltas[idx]) / (self.B * sigma)

    def test_adam_ars_update_equals_hand_computed_adam(self):
        env, ars = self._ars("adam")
        b1, b2, eps = 0.9, 0.999, 1e-8
        theta = torch.zeros(6)
        m = torch.zeros(6)
        v = torch.zeros(6)
        for j in range(1, 4):
            g = self._hand_g(env, theta, j - 1)
            m = b1 * m + (1 - b1) * g
            v = b2 * v + (1 - b2) * g**2
            theta = theta + self.ALPHA * (m / (1 - b1**j)) / ((v / (1 - b2**j)).sqrt() + eps)
            ars.step()
            got = parameters_to_vector(ars.policy.net.parameters()).detach()
            torch.testing.assert_close(got, theta, rtol=1e-5, atol=1e-6)
        assert ars.epoch == 3

    def test_ars_update_is_plain_ascent(self):
        env, ars = self._ars("sgd")
        theta = torch.zeros(6)
        for j in range(2):
            theta = theta + self.ALPHA * self._hand_g(env, theta, j)
            ars.step()
        torch.testing.assert_close(
            parameters_to_vector(ars.policy.net.parameters()).detach(), theta, rtol=1e-5, atol=1e-6
        )

    @staticmethod
    def _seeds_of_two_iterations(s: int, **kw) -> tuple[torch.Tensor, torch.Tensor]:
        """The scenario seeds the env saw in two ARS iterations of 3 directions x ``s``."""
        env = BanditEnv(batch_size=(2 * 3 * s,))
        ars = trainer_on(env, "ars", directions=3, noise=0.1, step_size=0.1, env=steps(1),
                         scenarios_per_direction=s, seed=0, **kw)
        ars.step()
        ars.step()
        first, second = env.seen_seeds
        return first, second

    def test_antithetic_pairs_share_scenarios_and_seeds_change_every_iteration(self):
        s = 2
        first, second = self._seeds_of_two_iterations(s)
        assert first.dtype == torch.int64 and first.shape == (12,)
        pairs = first.reshape(3, 2, s)  # [direction, sign, scenario]
        assert torch.equal(pairs[:, 0], pairs[:, 1])
        assert pairs[:, 0].unique().numel() == 3 * s  # distinct scenarios across directions
        assert not torch.equal(first, second)

    def test_shared_scenarios_give_every_direction_the_same_scenarios(self):
        s = 2
        first, second = self._seeds_of_two_iterations(s, shared_scenarios=True)
        grid = first.reshape(3, 2, s)  # [direction, sign, scenario]
        assert torch.equal(grid, grid[:1, :1].expand(3, 2, s))
        assert grid[0, 0].unique().numel() == s  # S distinct scenarios, shared by all
        assert not torch.equal(first, second)

    def test_normaliser_updates_from_training_rollouts_and_applies_next_iteration(self):
        env = LQREnv(batch_size=(8,), horizon=5, obs_offset=2.0, obs_scale=3.0)
        ars = trainer_on(env, "ars", directions=4, noise=0.05, step_size=0.01, env=steps(50),
                         std_min=0.0, seed=0)
        seen = []
        ars.collector.population.register_forward_pre_hook(lambda mod, args: seen.append(args[0].clone()))
        ars.step()
        obs = torch.cat(seen[:5])  # the 5 steps of the episode (done rows are stepped on, masked)
        assert ars.policy.normalizer.count.item() == 8 * 5 == obs.shape[0]
        torch.testing.assert_close(ars.policy.normalizer.loc, obs.mean(0), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(
            ars.policy.normalizer.inv_std, 1 / obs.std(0), rtol=1e-4, atol=1e-5
        )

    def test_v1_keeps_identity_normaliser(self):
        env = LQREnv(batch_size=(8,), horizon=5, obs_offset=2.0)
        ars = trainer_on(env, "ars", directions=4, noise=0.05, step_size=0.01, env=steps(50),
                         normalize_states=False)
        ars.step()
        assert ars.policy.normalizer.count.item() == 0
        assert torch.all(ars.policy.normalizer.inv_std == 1) and torch.all(
            ars.policy.normalizer.loc == 0
        )


class TestBadInput:
    @pytest.mark.parametrize("directions", [0, -2])
    def test_non_positive_directions(self, directions):
        with pytest.raises(DerbenchError, match="directions must be positive"):
            ARSConfig(directions=directions)

    def test_b_larger_than_n(self):
        with pytest.raises(DerbenchError, match="top_directions must be in 1..directions=4"):
            ARSConfig(directions=4, top_directions=5)

    def test_env_batch_must_match_the_population(self):
        env = BanditEnv(batch_size=(8,))
        policy = make_policy(
            policy_arch(kind="linear", obs_dim=2, action_low=[-1.0] * 3, action_high=[1.0] * 3)
        )
        with pytest.raises(ValueError, match=r"batch size \[16\]"):
            PopulationCollector(env=env, policy=policy, directions=4, noise=0.1,
                                scenarios_per_direction=2, max_steps=1, iterations=1)

    def test_bad_noise(self):
        with pytest.raises(DerbenchError, match="noise must be positive"):
            ARSConfig(noise=0.0)


class TestObjective:
    def test_the_surrogate_leaves_minus_g_as_the_gradient_bit_for_bit(self):
        policy = make_policy(policy_arch(kind="mlp", obs_dim=3, action_low=[-1.0] * 2,
                                         action_high=[1.0] * 2, hidden=(4,)), zero_init=False)
        n = policy.num_params
        batch = {"r_plus": torch.randn(5), "r_minus": torch.randn(5), "deltas": torch.randn(5, n)}
        from tensordict import TensorDict

        td = TensorDict(batch, batch_size=[])
        out = ARSLoss(policy, top_directions=3)(td)
        out["loss_ars"].backward()
        g, info = ars_gradient(batch["r_plus"], batch["r_minus"], batch["deltas"], 3)
        grad = parameters_to_vector([p.grad for p in policy.net.parameters()])
        assert torch.equal(grad, -g)
        assert out["sigma_r"].item() == pytest.approx(info["sigma_r"])
        assert out["g_norm"].item() == pytest.approx(float(g.norm()))


def _lqr_gain(env):
    """The finite-horizon LQR feedback of the first step (the optimal stationary-ish gain)."""
    a, b, r = env.A.double(), env.B.double(), env.R
    n, m = b.shape
    p = torch.zeros(n, n, dtype=torch.float64)
    for _ in range(env.horizon):
        k = torch.linalg.solve(r * torch.eye(m, dtype=torch.float64) + b.T @ p @ b, b.T @ p @ a)
        p = torch.eye(n, dtype=torch.float64) + a.T @ p @ (a - b @ k)
    return k.float()


class TestConvergence:
    @pytest.mark.parametrize("optimizer,step_size", [("adam", 0.05), ("sgd", 0.2)])
    def test_ars_reaches_the_lqr_controller_cost(self, optimizer, step_size):
        kw = dict(action_bound=10.0)
        env, eval_env = LQREnv(batch_size=(16,), **kw), LQREnv(batch_size=(128,), **kw)
        seeds = torch.arange(10**6, 10**6 + 128)
        arch = policy_arch(
            kind="linear", obs_dim=4, action_low=[-10.0] * 2, action_high=[10.0] * 2, squash="clip"
        )
        lqr = make_policy(arch)
        with torch.no_grad():
            lqr.net[0].weight.copy_(-_lqr_gain(env))

        def score(policy):
            return evaluate_policy(eval_env, to_module(policy), max_steps=50, scenario_seeds=seeds)[
                "eval/reward"
            ]

        zero, best = score(make_policy(arch)), score(lqr)
        assert best > zero + 10  # the control problem is not trivial
        ars = trainer_on(
            env,
            "adam-ars" if optimizer == "adam" else "ars",
            directions=8,
            top_directions=4,
            noise=0.05,
            step_size=step_size,
            squash="clip",
            normalize_states=False,
            env=steps(50),
            seed=0,
            epochs=60,
        )
        ars.train()
        reached = score(ars.policy)
        assert reached > best - 0.05 * abs(best), (zero, best, reached)

    @pytest.mark.parametrize("optimizer", ["adam", "sgd"])
    def test_v2_normalisation_solves_a_badly_scaled_quadratic_that_v1_cannot(self, optimizer):
        eval_env = ContextBanditEnv(batch_size=(256,))
        seeds = torch.arange(10**6, 10**6 + 256)
        arch = policy_arch(
            kind="linear", obs_dim=3, action_low=[-5.0] * 2, action_high=[5.0] * 2, squash="clip"
        )
        results = {}
        for v2 in (True, False):
            ars = trainer_on(
                ContextBanditEnv(batch_size=(64,)),
                "adam-ars" if optimizer == "adam" else "ars",
                directions=8,
                top_directions=4,
                noise=0.05,
                step_size=0.05,
                squash="clip",
                normalize_states=v2,
                scenarios_per_direction=4,
                env=steps(1),
                seed=0,
                epochs=100,
            )
            ars.train()
            results[v2] = evaluate_policy(
                eval_env, ars.policy_module(), max_steps=1, scenario_seeds=seeds
            )["eval/reward"]
        zero = evaluate_policy(
            eval_env, to_module(make_policy(arch)), max_steps=1, scenario_seeds=seeds
        )["eval/reward"]
        assert results[True] > 0.05 * zero  # within 5 % of the optimum 0 (zero policy: ~ -2.1)
        assert results[False] < 0.3 * zero
