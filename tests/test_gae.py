"""GAE against hand-computed episodes, with truncation and termination inside the batch."""

import torch

from iamappo.mappo import compute_gae


def test_gae_hand_computed_with_a_truncation_in_the_middle() -> None:
    # gamma = lambda = 0.5; V(s_t) = 0.5; the episode is truncated after t = 1 and bootstraps
    # from V(final state) = 2.0; after t = 3 the rollout ends and bootstraps from V(s_4) = 1.0.
    rewards = torch.tensor([1.0, 2.0, 3.0, 4.0])
    values = torch.full((4,), 0.5)
    next_values = torch.tensor([0.5, 2.0, 0.5, 1.0])
    dones = torch.tensor([False, True, False, False])
    adv, ret = compute_gae(rewards, values, next_values, dones, gamma=0.5, gae_lambda=0.5)
    # delta = r + 0.5 v' - 0.5 = [0.75, 2.5, 2.75, 4.0]
    # A_3 = 4.0; A_2 = 2.75 + 0.25 * 4.0 = 3.75; A_1 = 2.5 (episode ended); A_0 = 0.75 + 0.25 * 2.5
    torch.testing.assert_close(adv, torch.tensor([1.375, 2.5, 3.75, 4.0]))
    torch.testing.assert_close(ret, torch.tensor([1.875, 3.0, 4.25, 4.5]))


def test_gae_termination_bootstraps_nothing_and_envs_are_independent() -> None:
    # two envs side by side: env 0 terminates at t = 0 (next value 0), env 1 runs on
    rewards = torch.tensor([[1.0, 1.0], [1.0, 1.0]])
    values = torch.zeros(2, 2)
    next_values = torch.tensor([[0.0, 3.0], [2.0, 2.0]])
    dones = torch.tensor([[True, False], [False, False]])
    adv, _ = compute_gae(rewards, values, next_values, dones, gamma=0.9, gae_lambda=1.0)
    # env 0: A_0 = 1 (terminated); A_1 = 1 + 0.9 * 2 = 2.8
    # env 1: A_1 = 2.8; A_0 = 1 + 0.9 * 3 - 0 + 0.9 * A_1 = 3.7 + 2.52 = 6.22
    torch.testing.assert_close(adv, torch.tensor([[1.0, 6.22], [2.8, 2.8]]))


def test_gae_lambda_one_is_the_discounted_return_minus_value() -> None:
    gen = torch.Generator().manual_seed(0)
    r = torch.randn(6, generator=gen)
    v = torch.randn(6, generator=gen)
    last = torch.randn((), generator=gen)
    next_v = torch.cat([v[1:], last[None]])
    adv, ret = compute_gae(r, v, next_v, torch.zeros(6, dtype=torch.bool), 0.8, 1.0)
    want = [sum(0.8**k * r[t + k] for k in range(6 - t)) + 0.8 ** (6 - t) * last for t in range(6)]
    torch.testing.assert_close(ret, torch.stack(want))
    torch.testing.assert_close(adv, torch.stack(want) - v)
