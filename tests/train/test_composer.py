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
    # Unnormalised weights (the code form): they need not sum to 1.
    mixed = torch.tensor([[0.6, 0.7, 0.0]]).repeat(5, 1)
    torch.testing.assert_close(compose_action(mixed, means), 0.6 * means[:, 0] + 0.7 * means[:, 1],
                               rtol=1e-6, atol=1e-6)
    # Each weight is a PPO action, clamped to [-1, 1] as rl_games clamps actions: 2 e_0 acts as e_0.
    two = torch.tensor([[2.0, 0.0, -3.0]]).repeat(5, 1)
    expected = means[:, 0] - means[:, 2]
    torch.testing.assert_close(compose_action(two, means), expected, rtol=0, atol=0)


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


# --- the pieces the PHC+ composer stage uses -----------------------------------------------------
def test_each_primitive_keeps_its_own_normalizer():
    actors, norm0 = _primitives(2)
    norms = []
    for k in range(K):
        n = RunningNormalizer(OBS)
        n.update(torch.randn(40, OBS) * (k + 1) + k)
        norms.append(n)
    stack = PrimitiveStack(actors, norms)
    obs = torch.randn(7, OBS) * 3.0
    means = stack.means(obs)
    for k in range(K):
        assert torch.equal(means[:, k], actors[k](norms[k](obs)))
    with pytest.raises(ValueError, match="2 normalizers for 3 primitives"):
        PrimitiveStack(actors, norms[:2])


@pytest.mark.parametrize("activation", ["silu", "relu"])
def test_composer_starts_as_primitive_k(activation):
    torch.manual_seed(0)
    composer = Composer(OBS, K, hidden=(16, 16), activation=activation)
    composer.start_as_primitive(2)
    weights = composer(torch.randn(50, OBS) * 2.0)
    # a 1e-3 last layer on O(1) features: within 2e-2 of e_2 for every obs
    torch.testing.assert_close(weights, torch.tensor([[0.0, 0.0, 1.0]]).expand(50, K), atol=2e-2, rtol=0)
    with pytest.raises(ValueError, match="k must be"):
        composer.start_as_primitive(3)


def test_composed_action_env_steps_on_the_mixed_action():
    from fake_tracking_env import FakeTrackingEnv

    from train.composer import ComposedActionEnv

    torch.manual_seed(0)
    actors = [Actor(4, 2, (8,), "silu") for _ in range(2)]
    for a in actors:
        torch.nn.init.normal_(a.net[-1].weight)
    stack = PrimitiveStack(actors)
    env, twin = FakeTrackingEnv(6), FakeTrackingEnv(6)
    composed = ComposedActionEnv(env, stack)
    assert (composed.num_worlds, composed.obs_dim, composed.act_dim) == (6, 4, 2)
    torch.manual_seed(1)
    obs = composed.reset()
    torch.manual_seed(1)
    twin_obs = twin.reset()
    w = torch.rand(6, 2)
    expected_action = w[:, :1] * actors[0](twin_obs) + w[:, 1:] * actors[1](twin_obs)
    torch.manual_seed(2)
    got = composed.step(w)
    torch.manual_seed(2)
    want = twin.step(expected_action.detach())
    for a, b in zip(got[:3], want[:3]):
        torch.testing.assert_close(a, b)
    assert composed.clip_names == env.clip_names  # everything else is the wrapped env's
    state = composed.state_dict()
    composed.load_state_dict(state)
    assert torch.equal(composed._obs, got[0])


def test_one_hot_composer_export_is_that_primitive(tmp_path):
    """Two primitives and a composer trained by the runner, exported as one file: with the
    composer's weights set to e_0 the loaded teacher acts exactly as primitive 0's own export."""
    import dataclasses

    from fake_tracking_env import FakeTrackingEnv, tiny_config

    from train.composer import ComposedActionEnv
    from train.config import NetworkConfig
    from train.policy import export_phc_plus, export_policy, load_policy, load_primitive_stack, load_teacher
    from train.runner import Runner

    paths = []
    for k in range(2):
        torch.manual_seed(k)
        Runner(FakeTrackingEnv(32), tiny_config(tmp_path / f"p{k}", num_worlds=32, max_iterations=1)).learn()
        paths.append(tmp_path / f"p{k}" / "latest.pt")
    stack = load_primitive_stack(paths)
    cfg = tiny_config(tmp_path / "comp", num_worlds=32, max_iterations=1)
    cfg = dataclasses.replace(cfg, network=NetworkConfig(actor_hidden=(8,), critic_hidden=(8,), activation="relu"))
    composer = Composer(4, 2, (8,), "relu")
    Runner(ComposedActionEnv(FakeTrackingEnv(32), stack), cfg, actor=composer).learn()
    comp_path = tmp_path / "comp" / "latest.pt"
    ckpt = torch.load(comp_path, weights_only=True)
    assert ckpt["actor_kind"] == "composer" and ckpt["act_dim"] == 2
    with pytest.raises(ValueError, match=r"latest\.pt.*'actor_kind' is 'composer'"):
        load_policy(comp_path)

    out = export_phc_plus(paths, comp_path, tmp_path / "phc.safetensors", dtype=torch.float32)
    teacher = load_teacher(out)
    obs = torch.randn(16, 4, generator=torch.Generator().manual_seed(3)) * 2.0
    assert teacher(obs).shape == (16, 2) and teacher.num_primitives == 2

    # the composer set to e_0 (ReLU: exact 1 and 0) -> exactly primitive 0
    last = "net.0.2"
    ckpt["ppo"]["actor"][f"{last}.weight"].zero_()
    ckpt["ppo"]["actor"][f"{last}.bias"].copy_(torch.tensor([1.0, 0.0]))
    torch.save(ckpt, comp_path)
    one_hot = load_teacher(export_phc_plus(paths, comp_path, tmp_path / "one_hot.safetensors", dtype=torch.float32))
    p0 = load_teacher(export_policy(paths[0], tmp_path / "p0.safetensors", dtype=torch.float32))
    torch.testing.assert_close(one_hot.weights(obs), torch.tensor([[1.0, 0.0]]).expand(16, 2), rtol=0, atol=0)
    assert torch.equal(one_hot(obs), p0(obs))
    # bf16 export: close to the float32 one
    bf16 = load_teacher(export_phc_plus(paths, comp_path, tmp_path / "bf16.safetensors"))
    assert (bf16(obs) - one_hot(obs)).abs().max() < 0.02 * one_hot(obs).abs().max() + 1e-6
    with pytest.raises(ValueError, match=r"obs_dim.*934"):
        load_teacher(out, expect_obs_dim=934)


def test_export_primitive_is_that_primitive(tmp_path):
    """One primitive taken out of a PHC+ export (train.export_policy --primitive K) acts as the
    primitive inside the export (to float32 rounding), with its weights as stored, and carries its own stage's record; a file written before
    the per-primitive records lends the whole export's, and says so; bad requests name the file."""
    import dataclasses
    import json

    from fake_tracking_env import FakeTrackingEnv, tiny_config

    from train.composer import ComposedActionEnv
    from train.config import NetworkConfig
    from train.export_policy import main as export_main
    from train.policy import (export_phc_plus, export_primitive, load_policy, load_primitive_stack, load_teacher,
                              read_safetensors_with_meta, write_safetensors)
    from train.runner import Runner

    paths = []
    for k in range(2):
        torch.manual_seed(k)
        Runner(FakeTrackingEnv(32), tiny_config(tmp_path / f"p{k}", num_worlds=32, max_iterations=k + 1)).learn()
        paths.append(tmp_path / f"p{k}" / "latest.pt")
    stack = load_primitive_stack(paths)
    cfg = dataclasses.replace(tiny_config(tmp_path / "comp", num_worlds=32, max_iterations=1),
                              network=NetworkConfig(actor_hidden=(8,), critic_hidden=(8,), activation="relu"))
    Runner(ComposedActionEnv(FakeTrackingEnv(32), stack), cfg, actor=Composer(4, 2, (8,), "relu")).learn()
    bundle = export_phc_plus(paths, tmp_path / "comp" / "latest.pt", tmp_path / "phc.safetensors")
    obs = torch.randn(16, 4, generator=torch.Generator().manual_seed(5)) * 2.0
    inside = load_teacher(bundle).stack.means(obs)
    for k in range(2):
        out = tmp_path / f"prim{k}.safetensors"
        export_main([str(bundle), str(out), "--primitive", str(k)])
        policy = load_policy(out)
        # the bf16 weights as stored, run in float32 as the bundle's stack runs them (the
        # normalisers' square roots differ in the last bit: Policy takes it in float64)
        torch.testing.assert_close(policy(obs), inside[:, k], rtol=1e-5, atol=1e-6)
        assert {n: v.dtype for n, v in read_safetensors_with_meta(out)[1].items() if n.startswith("actor.")} == \
            {n[len(f"primitive{k}."):]: v.dtype for n, v in read_safetensors_with_meta(bundle)[1].items()
             if n.startswith(f"primitive{k}.actor.")}
        step = torch.load(paths[k], weights_only=False)
        assert policy.meta["samples"] == int(step["samples"]) and policy.meta["iteration"] == int(step["iteration"])
        assert policy.meta["record_source"] == f"primitive {k}"
    assert load_policy(tmp_path / "prim0.safetensors").meta["iteration"] != load_policy(
        tmp_path / "prim1.safetensors").meta["iteration"]

    # a bundle without the per-primitive records (exports before them): the whole export's record
    meta, tensors = read_safetensors_with_meta(bundle)
    del meta["primitives"]
    old = write_safetensors(tmp_path / "old.safetensors", tensors, {"policy": json.dumps(meta)})
    legacy = load_policy(export_primitive(old, 1, tmp_path / "legacy1.safetensors"))
    assert legacy.meta["samples"] == meta["samples"] and "predates" in legacy.meta["record_source"]
    assert torch.equal(legacy(obs), load_policy(tmp_path / "prim1.safetensors")(obs))

    with pytest.raises(ValueError, match=r"phc\.safetensors: primitive 2 asked for, the file holds 2"):
        export_primitive(bundle, 2, tmp_path / "x.safetensors")
    with pytest.raises(ValueError, match=r"prim0\.safetensors: metadata field 'kind' is 'ppo-mlp'"):
        export_primitive(tmp_path / "prim0.safetensors", 0, tmp_path / "x.safetensors")
    assert not (tmp_path / "x.safetensors").exists()

