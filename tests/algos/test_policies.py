import pytest
import torch
from tensordict import TensorDict
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from derbench.algos.policies import PopulationPolicy, make_policy, policy_arch, to_module


def _arch(kind, squash="tanh", obs_dim=9):
    return policy_arch(
        kind=kind, obs_dim=obs_dim, action_low=[-0.1] * 3, action_high=[0.1] * 3, squash=squash
    )


class TestPolicies:
    @pytest.mark.parametrize("kind", ["linear", "mlp"])
    def test_zero_initialised_policy_outputs_the_centre_of_the_bounds(self, kind):
        policy = make_policy(_arch(kind))
        assert all(torch.all(p == 0) for p in policy.net.parameters())
        out = policy(torch.randn(5, 9))
        assert out.shape == (5, 3)
        assert torch.all(out == 0)

    def test_linear_policy_is_a_matrix_and_mlp_has_16_16(self):
        linear = make_policy(_arch("linear"))
        assert [tuple(p.shape) for p in linear.net.parameters()] == [(3, 9)]
        mlp = make_policy(_arch("mlp"))
        assert [tuple(p.shape) for p in mlp.net.parameters()] == [
            (16, 9),
            (16,),
            (16, 16),
            (16,),
            (3, 16),
            (3,),
        ]
        assert isinstance(mlp.net[1], torch.nn.Tanh)

    @pytest.mark.parametrize("squash", ["tanh", "clip"])
    def test_actions_stay_in_bounds(self, squash):
        policy = make_policy(_arch("linear", squash), zero_init=False)
        with torch.no_grad():
            policy.net[0].weight.fill_(5.0)
        out = policy(torch.randn(100, 9) * 10)
        assert out.abs().max() <= 0.1 + 1e-7
        assert out.abs().max() > 0.09  # saturates, so the squash really acts

    def test_tanh_squash_is_tanh_times_high(self):
        policy = make_policy(_arch("linear", "tanh"), zero_init=False)
        x = torch.randn(4, 9)
        torch.testing.assert_close(policy(x), 0.1 * torch.tanh(policy.net(x)))

    def test_tensordict_module_reads_observation_and_writes_action(self):
        module = to_module(make_policy(_arch("mlp"), zero_init=False))
        td = module(TensorDict({"observation": torch.randn(6, 9)}, batch_size=[6]))
        assert td["action"].shape == (6, 3)

    def test_bad_kind_and_activation(self):
        with pytest.raises(ValueError, match="unknown policy kind"):
            make_policy(_arch("conv"))
        arch = _arch("mlp")
        arch["activation"] = "swish"
        with pytest.raises(ValueError, match="unknown activation"):
            make_policy(arch)


class TestPopulationPolicy:
    @pytest.mark.parametrize("kind", ["linear", "mlp"])
    @pytest.mark.parametrize("scenarios", [1, 3])
    def test_each_member_equals_the_single_policy_with_its_parameters(self, kind, scenarios):
        torch.manual_seed(0)
        policy = make_policy(_arch(kind), zero_init=False)
        policy.normalizer.update(torch.randn(50, 9) * 3 + 1)
        policy.normalizer.sync()
        pop = PopulationPolicy(policy)
        members = 6
        theta = torch.randn(members, pop.num_params) * 0.3
        pop.set_population(theta)
        obs = torch.randn(members * scenarios, 9)
        out = pop(obs)
        reference = make_policy(_arch(kind), zero_init=False)
        reference.load_state_dict(policy.state_dict())
        for m in range(members):
            vector_to_parameters(theta[m], reference.net.parameters())
            rows = slice(m * scenarios, (m + 1) * scenarios)
            torch.testing.assert_close(out[rows], reference(obs[rows]), rtol=1e-5, atol=1e-6)

    def test_parameter_order_matches_parameters_to_vector(self):
        policy = make_policy(_arch("mlp"), zero_init=False)
        pop = PopulationPolicy(policy)
        theta = parameters_to_vector(policy.net.parameters()).detach().unsqueeze(0)
        pop.set_population(theta)
        obs = torch.randn(4, 9)
        torch.testing.assert_close(pop(obs), policy(obs))

    def test_shape_errors(self):
        pop = PopulationPolicy(make_policy(_arch("linear")))
        with pytest.raises(RuntimeError, match="set_population"):
            pop(torch.zeros(4, 9))
        with pytest.raises(ValueError, match=r"\[P, 27\]"):
            pop.set_population(torch.zeros(4, 26))
        pop.set_population(torch.zeros(4, 27))
        with pytest.raises(ValueError, match="P=4"):
            pop(torch.zeros(6, 9))
