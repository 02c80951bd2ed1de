"""Primitives + composer: a one-hot weight reproduces that primitive's mean exactly, the primitives
are frozen (no grad, unchanged by an optimiser step), gradient reaches the composer only."""

import pytest
import torch

from train.composer import Composer, PrimitiveStack, compose_action
from train.networks import Actor
from train.normalizer import RunningNormalizer

OBS, ACT, K = 6, 3, 3


def _primitives(seed=0):
    torch.manual_seed(seed)
    actors = [Actor(OBS, ACT, (8, 8), "silu") for _ in range(K)]
    for a in actors:  # larger last layer than the init so the primitives' means differ visibly
        torch.nn.init.normal_(a.net[-1].weight)
    norm = RunningNormalizer(OBS)
    norm.update(torch.randn(50, OBS) * 2.0 + 1.0)
    return actors, norm


def test_one_hot_weight_gives_that_primitive_mean_exactly():
    actors, norm = _primitives()
    stack = PrimitiveStack(actors, norm)
    obs = torch.randn(5, OBS) * 2.0
    means = stack.means(obs)
    assert means.shape == (5, K, ACT)
    for k in range(K):
        one_hot = torch.zeros(5, K)
        one_hot[:, k] = 1.0
        expected = actors[k](norm(obs))  # the primitive on its own, with its own obs stats
        assert torch.equal(compose_action(one_hot, means), expected)

    # Through the composer: ReLU end + zero last weights + bias e_1 -> exactly one-hot on primitive 1.
    composer = Composer(OBS, K, hidden=(4,), activation="relu")
    with torch.no_grad():
        composer.last_linear.weight.zero_()
        composer.last_linear.bias.copy_(torch.tensor([-0.5, 1.0, 0.0]))
    weights = composer(torch.randn(5, OBS))
    assert torch.equal(weights, torch.tensor([[0.0, 1.0, 0.0]]).repeat(5, 1))
    assert torch.equal(compose_action(weights, means), actors[1](norm(obs)))
    # Unnormalised weights (the code form): 2 * e_0 doubles primitive 0's action.
    two = torch.tensor([[2.0, 0.0, 0.0]]).repeat(5, 1)
    torch.testing.assert_close(compose_action(two, means), 2.0 * means[:, 0], rtol=0, atol=0)


def test_composer_ends_with_activation_no_softmax():
    composer = Composer(OBS, K, hidden=(4,), activation="silu")
    assert isinstance(composer.net[-1], torch.nn.SiLU)
    with torch.no_grad():
        composer.last_linear.weight.zero_()
        composer.last_linear.bias.copy_(torch.tensor([1.0, 2.0, -1.0]))
    weights = composer(torch.zeros(1, OBS))
    torch.testing.assert_close(weights, torch.nn.functional.silu(torch.tensor([[1.0, 2.0, -1.0]])))
    assert not torch.isclose(weights.sum(), torch.tensor(1.0))


def test_primitives_frozen_gradient_reaches_composer_only():
    actors, norm = _primitives(1)
    stack = PrimitiveStack(actors, norm)
    composer = Composer(OBS, K, hidden=(8,), activation="silu")
    assert all(not p.requires_grad for p in stack.parameters())
    stack.train()
    assert not stack.training and not stack.primitives[0].training
    before = [p.clone() for p in stack.parameters()]
    composer_before = [p.clone() for p in composer.parameters()]
    # Even an optimiser that (wrongly) holds the primitives' parameters leaves them unchanged.
    opt = torch.optim.Adam(list(composer.parameters()) + list(stack.parameters()), lr=1e-2)

    obs = torch.randn(16, OBS)
    action = compose_action(composer(norm(obs)), stack.means(obs))
    loss = (action - 1.0).square().mean()
    loss.backward()
    assert all(p.grad is None for p in stack.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in composer.parameters())
    opt.step()
    assert all(torch.equal(a, b) for a, b in zip(before, stack.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(composer_before, composer.parameters()))
    # The stack holds copies: the original actors stay trainable.
    assert all(p.requires_grad for p in actors[0].parameters())


def test_bad_shapes_raise():
    actors, _ = _primitives()
    with pytest.raises(ValueError, match="disagree"):
        PrimitiveStack(actors + [Actor(OBS, ACT + 1, (4,))])
    with pytest.raises(ValueError, match="at least one"):
        PrimitiveStack([])
    with pytest.raises(ValueError, match="do not match"):
        compose_action(torch.zeros(2, K + 1), torch.zeros(2, K, ACT))
