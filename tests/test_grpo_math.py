"""roxdrive.grpo against independent computations: hand numbers, brute-force sums, the analytic REINFORCE
gradient of a two-anchor toy policy."""

import math

import pytest
import torch

from roxdrive import grpo


def test_discounted_returns_hand_numbers():
    rewards = torch.tensor([[[1.0, 0.5, -5.0], [0.2, float("nan"), 9.0]]], dtype=torch.float64)  # (1, 2, 3)
    valid = torch.tensor([[[True, True, True], [True, False, False]]])
    returns = grpo.discounted_returns(rewards, valid, gamma=0.9)
    assert returns.shape == (1, 2)
    assert returns[0, 0].item() == pytest.approx(1.0 + 0.9 * 0.5 + 0.81 * -5.0)
    assert returns[0, 1].item() == pytest.approx(0.2)  # the NaN of a step not taken is ignored


def test_group_advantages_hand_numbers_all_equal_and_singleton():
    returns = torch.tensor([[1.0, 2.0, 3.0, 100.0],     # last rollout dropped (unfaithful)
                            [0.7, 0.7, 0.7, 0.7],       # all equal: no signal
                            [5.0, 1.0, 2.0, 3.0],       # one kept rollout: skipped
                            [0.0, 0.0, 0.0, 10.0]], dtype=torch.float64)  # clipping at A_max
    keep = torch.tensor([[True, True, True, False], [True] * 4, [True, False, False, False], [True] * 4])
    out = grpo.group_advantages(returns, keep, a_max=1.5, eps=1e-12)
    sigma = math.sqrt(2.0 / 3.0)  # population std of {1, 2, 3}
    assert out.advantage[0].tolist() == pytest.approx([-1 / sigma, 0.0, 1 / sigma, 0.0])
    assert out.advantage[1].tolist() == [0.0] * 4
    assert out.advantage[2].tolist() == [0.0] * 4
    # {0, 0, 0, 10}: mean 2.5, std sqrt(18.75); (10 - 2.5) / 4.33 = 1.73 -> clipped to 1.5
    assert out.advantage[3].tolist() == pytest.approx([-2.5 / math.sqrt(18.75)] * 3 + [1.5])
    assert out.is_zero_std_group.tolist() == [False, True, False, False]
    assert out.is_skipped_group.tolist() == [False, False, True, False]


def test_all_equal_group_in_float32_gives_exact_zeros_not_noise():
    returns = torch.full((1, 6), 0.1, dtype=torch.float32) + torch.tensor([0, 1e-8, 0, -1e-8, 0, 0])
    out = grpo.group_advantages(returns, torch.ones(1, 6, dtype=torch.bool))
    assert out.is_zero_std_group.item() and out.advantage.abs().max().item() == 0.0


def test_rollout_logprob_and_masked_mean():
    logp = torch.tensor([[-1.0, -2.0, -30.0], [-0.5, -0.5, -0.5]])
    valid = torch.tensor([[True, True, False], [False, False, False]])
    assert grpo.rollout_logprob(logp, valid).tolist() == [-1.5, 0.0]


def test_selected_logprob_matches_softmax():
    logits = torch.tensor([[0.0, math.log(3.0)]])  # p = (1/4, 3/4)
    assert grpo.selected_logprob(logits, torch.tensor([1])).item() == pytest.approx(math.log(0.75))
    with pytest.raises(ValueError, match="index"):
        grpo.selected_logprob(logits, torch.tensor([2]))


def test_cl_grpo_gradient_equals_analytic_reinforce_on_two_anchor_policy():
    """Policy pi(k) = softmax(theta) over K = 2 anchors, shared by every state. Two scenes:
    scene 0 keeps 3 rollouts, scene 1 keeps 1 (skipped). d/dtheta log pi(k) = onehot(k) - p."""
    theta = torch.tensor([0.3, -0.4], dtype=torch.float64, requires_grad=True)
    actions = torch.tensor([[[0, 1], [1, 1], [0, 0]], [[1, 0], [0, 0], [1, 1]]])  # (B=2, G=3, L=2)
    valid = torch.tensor([[[True, True], [True, False], [True, True]], [[True, True]] * 3])
    keep = torch.tensor([[True, True, True], [True, False, False]])
    adv = torch.tensor([[1.0, -0.5, 2.0], [3.0, 0.0, 0.0]], dtype=torch.float64)
    logits = theta.expand(2, 3, 2, 2)
    logp = grpo.selected_logprob(logits, actions)
    loss = grpo.cl_grpo_loss(adv, grpo.rollout_logprob(logp, valid), keep)
    (grad,) = torch.autograd.grad(loss, theta)

    p = torch.softmax(theta.detach(), 0)
    expected = torch.zeros(2, dtype=torch.float64)
    for g in range(3):  # scene 0 only; the skipped scene contributes nothing
        steps = [s for s in range(2) if valid[0, g, s]]
        score = sum(torch.nn.functional.one_hot(actions[0, g, s], 2).double() - p for s in steps) / len(steps)
        expected -= adv[0, g] * score / 3
    assert torch.allclose(grad, expected)


def test_cl_grpo_loss_all_skipped_is_differentiable_zero():
    theta = torch.zeros(2, requires_grad=True)
    mean_logp = torch.log_softmax(theta, 0)[None, :].expand(3, 2)
    loss = grpo.cl_grpo_loss(torch.ones(3, 2), mean_logp, torch.tensor([[True, False]] * 3))
    loss.backward()
    assert loss.item() == 0.0 and theta.grad.abs().sum().item() == 0.0


def test_categorical_kl_and_entropy_vs_brute_force():
    torch.manual_seed(0)
    p_logits, q_logits = torch.randn(5, 7, dtype=torch.float64), torch.randn(5, 7, dtype=torch.float64)
    kl, ent = grpo.categorical_kl(p_logits, q_logits), grpo.categorical_entropy(p_logits)
    for i in range(5):
        zp = sum(math.exp(v) for v in p_logits[i].tolist())
        zq = sum(math.exp(v) for v in q_logits[i].tolist())
        p = [math.exp(v) / zp for v in p_logits[i].tolist()]
        q = [math.exp(v) / zq for v in q_logits[i].tolist()]
        assert kl[i].item() == pytest.approx(sum(a * math.log(a / b) for a, b in zip(p, q, strict=True)), rel=1e-10)
        assert ent[i].item() == pytest.approx(-sum(a * math.log(a) for a in p), rel=1e-10)
    assert (grpo.categorical_kl(torch.randn(100, 9) * 5, torch.randn(100, 9) * 5) >= -1e-6).all()
    assert grpo.categorical_kl(p_logits, p_logits + 2.0).abs().max().item() < 1e-12  # same distribution
    assert grpo.categorical_entropy(torch.zeros(4)).item() == pytest.approx(math.log(4))


def test_regularization_averages_steps_then_rollouts_then_scenes():
    per_step = torch.tensor([[[1.0, 3.0], [5.0, 100.0], [7.0, 7.0]],
                             [[2.0, 2.0], [4.0, 4.0], [9.0, 9.0]],
                             [[50.0, 50.0], [0.0, 0.0], [0.0, 0.0]]])  # (B=3, G=3, L=2)
    valid = torch.tensor([[[True, True], [True, False], [True, True]]] * 3)
    keep = torch.tensor([[True, True, False], [True, True, True], [True, False, False]])
    # scene 0: mean(2, 5) = 3.5; scene 1: mean(2, 4, 9) = 5; scene 2 skipped
    assert grpo.regularization(per_step, valid, keep).item() == pytest.approx((3.5 + 5.0) / 2)


def test_budget_normaliser_divides_by_the_group_budget_not_the_kept_count():
    """Dr. GRPO's constant normaliser: kept values of the non-skipped scenes summed, over sum_b slots_b."""
    values = torch.tensor([[1.0, 2.0, 100.0], [3.0, 100.0, 100.0], [4.0, 5.0, 6.0]])
    keep = torch.tensor([[True, True, False], [True, False, False], [True, True, True]])
    slots = torch.tensor([3, 3, 3])
    assert grpo.group_mean(values, keep).item() == pytest.approx((1.5 + 5.0) / 2)  # Eq. 11's 1/|G*|
    assert grpo.group_mean(values, keep, slots).item() == pytest.approx((1 + 2 + 4 + 5 + 6) / 9)  # scene 1 skipped
    fewer = keep.clone()
    fewer[2, 2] = False  # a filter drops one rollout: the kept mean's divisor shrinks, the budget's does not
    assert grpo.group_mean(values, fewer, slots).item() == pytest.approx((1 + 2 + 4 + 5) / 9)
    assert grpo.group_mean(values, fewer).item() == pytest.approx((1.5 + 4.5) / 2)
    theta = torch.zeros(2, dtype=torch.float64, requires_grad=True)  # the loss's gradient scales the same way
    mean_logp = torch.log_softmax(theta, 0)[torch.tensor([[0, 1, 0], [0, 0, 0], [1, 1, 0]])]
    adv = torch.tensor([[1.0, -1.0, 0.0], [0.0, 0.0, 0.0], [2.0, -2.0, 0.0]], dtype=torch.float64)
    (grad,) = torch.autograd.grad(grpo.cl_grpo_loss(adv, mean_logp, fewer, slots), theta)
    d = torch.tensor([[0.5, -0.5], [-0.5, 0.5]], dtype=torch.float64)  # d log pi(k) / d theta at theta = 0
    expected = -(1.0 * d[0] - 1.0 * d[1] + 2.0 * d[1] - 2.0 * d[1]) / 9  # the kept rows of scenes 0 and 2
    torch.testing.assert_close(grad, expected)
    with pytest.raises(ValueError, match="slots"):
        grpo.group_mean(values, keep, torch.tensor([1, 3, 3]))


def test_total_loss_and_bad_arguments():
    assert grpo.total_loss(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(3.0), beta=0.4, lam=0.1).item() \
        == pytest.approx(1.0 + 0.8 - 0.3)
    with pytest.raises(ValueError, match="gamma"):
        grpo.discounted_returns(torch.zeros(1, 2), torch.ones(1, 2, dtype=torch.bool), gamma=0.0)
    with pytest.raises(ValueError, match="keep"):
        grpo.group_advantages(torch.zeros(2, 3), torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="valid"):
        grpo.rollout_logprob(torch.zeros(2, 3), torch.ones(2, 3))


def test_total_loss_gradient_matches_finite_differences_in_float64():
    """Eq. 4 through every term (GRPO, exact KL to a fixed reference, exact entropy) by gradcheck."""
    gen = torch.Generator().manual_seed(0)
    ref_logits = torch.randn(2, 3, 2, 4, dtype=torch.float64, generator=gen)  # (B, G, L, K)
    actions = torch.randint(0, 4, (2, 3, 2), generator=gen)
    valid = torch.tensor([[[True, True], [True, False], [True, True]], [[True, True]] * 3])
    keep = torch.tensor([[True, True, False], [True, True, True]])
    adv = torch.randn(2, 3, dtype=torch.float64, generator=gen)

    def objective(logits):
        mean_logp = grpo.rollout_logprob(grpo.selected_logprob(logits, actions), valid)
        kl = grpo.regularization(grpo.categorical_kl(logits, ref_logits), valid, keep)
        ent = grpo.regularization(grpo.categorical_entropy(logits), valid, keep)
        return grpo.total_loss(grpo.cl_grpo_loss(adv, mean_logp, keep), kl, ent, beta=0.4, lam=1e-3)

    logits = torch.randn(2, 3, 2, 4, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(objective, (logits,))
    # at pi_theta = pi_ref the KL term has zero gradient: only GRPO and entropy remain
    at_ref = ref_logits.clone().requires_grad_(True)
    (g_kl,) = torch.autograd.grad(grpo.regularization(grpo.categorical_kl(at_ref, ref_logits), valid, keep), at_ref)
    assert g_kl.abs().max().item() < 1e-12


def test_advantage_scales_hand_numbers():
    # two scenes: a crash-vs-safe-like spread (1 vs 3) and a few-centimetres spread (0 vs 0.2); a dropped rollout
    # (keep False, return 100) enters no statistic
    returns = torch.tensor([[1.0, 3.0, 100.0], [0.0, 0.2, 0.0]], dtype=torch.float64)
    keep = torch.tensor([[True, True, False], [True, True, False]])
    group = grpo.group_advantages(returns, keep, scale="group").advantage
    assert torch.allclose(group, torch.tensor([[-1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]], dtype=torch.float64))
    # batch: kept returns 1, 3, 0, 0.2 -> mean 1.05, population variance 5.63 / 4 = 1.4075
    sigma = math.sqrt(1.4075)
    batch = grpo.group_advantages(returns, keep, scale="batch").advantage
    expected = torch.tensor([[-1 / sigma, 1 / sigma, 0.0], [-0.1 / sigma, 0.1 / sigma, 0.0]], dtype=torch.float64)
    assert torch.allclose(batch, expected)
    assert batch[0, 1].item() == pytest.approx(0.842900, abs=1e-6)
    none = grpo.group_advantages(returns, keep, scale="none").advantage
    assert torch.allclose(none, torch.tensor([[-1.0, 1.0, 0.0], [-0.1, 0.1, 0.0]], dtype=torch.float64))
    # clipping at a_max applies in every mode: centred returns of -5 / +5 reward units clip to -3 / 3
    wide = grpo.group_advantages(torch.tensor([[-5.0, 5.0]]), torch.ones(1, 2, dtype=torch.bool), scale="none")
    assert wide.advantage.tolist() == [[-3.0, 3.0]]
    with pytest.raises(ValueError, match="scale='rank'"):
        grpo.group_advantages(returns, keep, scale="rank")


def test_advantage_scales_keep_zero_std_and_skipped_groups_at_zero():
    returns = torch.tensor([[2.0, 2.0], [1.0, 4.0], [7.0, 0.0]])
    keep = torch.tensor([[True, True], [True, True], [True, False]])
    for scale in grpo.ADVANTAGE_SCALES:
        adv = grpo.group_advantages(returns, keep, scale=scale)
        assert adv.advantage[0].tolist() == [0.0, 0.0] and adv.advantage[2].tolist() == [0.0, 0.0]
        assert adv.is_zero_std_group.tolist() == [True, False, False]
        assert adv.is_skipped_group.tolist() == [False, False, True]
        assert adv.advantage[1, 0] < 0 < adv.advantage[1, 1]


def test_group_outcomes_and_advantage_share_hand_numbers():
    is_failed = torch.tensor([[True, False, False], [False, False, False], [True, True, False], [True, True, True]])
    keep = torch.tensor([[True, True, True], [True, True, True], [True, True, False], [False, False, False]])
    out = grpo.group_outcomes(is_failed, keep)
    # scene 2's only safe rollout is dropped: all kept ones failed; scene 3 keeps nothing
    assert out.is_mixed_group.tolist() == [True, False, False, False]
    assert out.is_all_safe_group.tolist() == [False, True, False, False]
    assert out.is_all_failed_group.tolist() == [False, False, True, False]
    advantage = torch.tensor([[-1.0, 0.5, 0.5], [0.5, -0.25, -0.25], [1.0, -1.0, 0.0], [0.0, 0.0, 0.0]])
    # |A| per scene: 2, 1, 2, 0 -> all-safe share 1 / 5, mixed share 2 / 5
    assert grpo.advantage_share(advantage, out.is_all_safe_group).item() == pytest.approx(0.2)
    assert grpo.advantage_share(advantage, out.is_mixed_group).item() == pytest.approx(0.4)
    assert grpo.advantage_share(torch.zeros(2, 2), torch.tensor([True, False])).item() == 0.0


@pytest.mark.parametrize("scale", grpo.ADVANTAGE_SCALES)
def test_dropped_slots_may_hold_nan_and_a_kept_nan_is_an_error(scale):
    """Dropped rollouts' returns are never read (NaN and inf there change nothing); a non-finite kept return is a
    clear error, never NaN advantages."""
    keep = torch.tensor([[True, True, True, False], [True, False, True, False]])
    finite = torch.tensor([[1.0, 2.0, 4.0, 100.0], [0.5, 100.0, -1.0, 100.0]], dtype=torch.float64)
    poisoned = finite.clone()
    poisoned[0, 3], poisoned[1, 1], poisoned[1, 3] = float("nan"), float("inf"), float("nan")
    reference = grpo.group_advantages(finite, keep, scale=scale)
    result = grpo.group_advantages(poisoned, keep, scale=scale)
    assert torch.isfinite(result.advantage).all()
    torch.testing.assert_close(result.advantage, reference.advantage, rtol=0, atol=0)
    # by hand (group scale): scene 0 is (1, 2, 4) - 7/3 over the population std of (1, 2, 4)
    if scale == "group":
        centred = torch.tensor([1.0, 2.0, 4.0], dtype=torch.float64) - 7.0 / 3.0
        torch.testing.assert_close(result.advantage[0, :3], centred / centred.pow(2).mean().sqrt())
    for bad in (float("nan"), float("inf")):
        kept_bad = finite.clone()
        kept_bad[1, 2] = bad
        with pytest.raises(ValueError, match=r"kept rollouts must be finite.*\[\[1, 2\]\]"):
            grpo.group_advantages(kept_bad, keep, scale=scale)
