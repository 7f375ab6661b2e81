"""The policy networks: the paper's CNN on 160 × 120 images, the MLP, and NetworkPolicy on env observations."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from spnets_gym.policies.networks import (
    CNNPolicyNet,
    MLPPolicyNet,
    NetworkConfig,
    NetworkPolicy,
    build_network,
)


def test_cnn_shapes_for_160_by_120() -> None:
    """The paper's CNN: conv 10 × 3×3 stride 2 gives (B, 10, 59, 79) on 120 × 160, then 100 units, then C tanh outputs."""
    net = CNNPolicyNet(3, height=120, width=160)
    assert net.feature_shape == (10, 59, 79)
    assert net.conv.out_channels == 10 and net.conv.kernel_size == (3, 3) and net.conv.stride == (2, 2)
    assert net.hidden.in_features == 10 * 59 * 79 and net.hidden.out_features == 100 and net.out.out_features == 3
    labels = np.zeros((4, 120, 160, 1), dtype=np.uint8)
    labels[:, 40:60, 70:90] = 255
    out = net(torch.as_tensor(labels))
    assert out.shape == (4, 3) and bool((out.abs() < 1).all())
    soft = torch.rand(2, 120, 160, requires_grad=True)  # the differentiable soft image (B, H, W)
    net(soft).sum().backward()
    assert soft.grad is not None and soft.grad.shape == (2, 120, 160) and net.conv.weight.grad is not None
    with pytest.raises(ValueError, match="120, 160"):
        net(torch.zeros(1, 60, 80))


def test_mlp_and_network_policy_take_env_observations() -> None:
    """build_network picks the MLP for state vectors; NetworkPolicy turns NumPy observations into float32 actions in [-1, 1]."""
    net = build_network(NetworkConfig(), "state", action_dim=2, observation_dim=7)
    assert isinstance(net, MLPPolicyNet)
    policy = NetworkPolicy(net)
    actions = policy.act(np.random.default_rng(0).normal(size=(5, 7)).astype(np.float32), state=None)
    assert actions.shape == (5, 2) and actions.dtype == np.float32 and np.all(np.abs(actions) <= 1)
    cnn = NetworkPolicy(build_network(NetworkConfig(), "pixels", action_dim=1, image_size=(160, 120)))
    assert cnn.act(np.zeros((3, 120, 160, 1), dtype=np.uint8), state=None).shape == (3, 1)
    with pytest.raises(ValueError, match="obs_mode 'pixels'"):
        build_network(NetworkConfig(kind="cnn"), "state", action_dim=1, observation_dim=3)
    with pytest.raises(ValueError, match="normalize_observations"):
        build_network(NetworkConfig(normalize_observations=True), "pixels", action_dim=1, image_size=(160, 120))
    with pytest.raises(ValueError, match="normalize_observations"):
        NetworkConfig(normalize_observations=1)


def test_cnn_options_and_their_checks() -> None:
    """ELU and LayerNorm change the CNN's hidden layer (the same parameters: LayerNorm has no affine part); bad
    values and MLP use are named errors."""
    images = torch.zeros(6, 24, 32)
    images[:3, 5:9, 10:14] = 1.0
    paper = CNNPolicyNet(1, height=24, width=32, config=NetworkConfig(kind="cnn"))
    normed = CNNPolicyNet(1, height=24, width=32, config=NetworkConfig(kind="cnn", activation="elu", layer_norm=True))
    assert [p.shape for p in paper.parameters()] == [p.shape for p in normed.parameters()]
    normed.load_state_dict(paper.state_dict())
    hidden, _ = normed._hidden_and_output(images)
    assert hidden.mean(dim=1).abs().max() < 1e-5 and torch.allclose(hidden.var(dim=1, unbiased=False),
                                                                      torch.ones(6), atol=1e-2)
    assert not torch.allclose(paper(images), normed(images))
    with pytest.raises(ValueError, match="activation must be one of"):
        NetworkConfig(activation="gelu")
    with pytest.raises(ValueError, match="layer_norm must be true or false"):
        NetworkConfig(layer_norm="yes")
    with pytest.raises(ValueError, match="shape the CNN"):
        build_network(NetworkConfig(layer_norm=True), "state", action_dim=1, observation_dim=3)


def test_activity_reports_dead_units_and_saturated_actions() -> None:
    """activity() counts hidden units inactive on every image and saturated actions: a healthy fresh network has
    neither; a hidden bias of -1e3 kills every unit (the output is then a constant with zero gradient); an
    output bias of 5 saturates every action."""
    images = torch.rand(4, 24, 32)
    net = CNNPolicyNet(2, height=24, width=32)
    fresh = net.activity(images)
    assert fresh["dead_units"] < 0.5 and fresh["saturated_actions"] == 0.0
    with torch.no_grad():
        net.hidden.bias.fill_(-1e3)
    assert net.activity(images)["dead_units"] == 1.0
    net(images).sum().backward()
    assert net.hidden.weight.grad.abs().max() == 0.0  # what "dead" means: no gradient reaches the layer
    with torch.no_grad():
        net.hidden.bias.zero_()
        net.out.bias.fill_(5.0)
    assert net.activity(images)["saturated_actions"] == 1.0
    mlp = MLPPolicyNet(3, 1, config=NetworkConfig(kind="mlp", mlp_hidden=(4,)))
    states = torch.randn(5, 3)
    assert mlp.activity(states) == {"dead_units": 0.0, "saturated_actions": 0.0}
    with torch.no_grad():
        mlp.body[0].bias.fill_(10.0)
        mlp.out.bias.fill_(-4.0)
    assert mlp.activity(states) == {"dead_units": 1.0, "saturated_actions": 1.0}


def test_mirror_signs_make_the_policy_equivariant() -> None:
    """mirror_signs: flipping the image left-right multiplies each action by its sign, exactly, for any weights
    (catching's CW sequences are the mirror images of its CCW ones); the signs must fit the actions."""
    config = NetworkConfig(kind="cnn", layer_norm=True, mirror_signs=(-1, 1))
    net = CNNPolicyNet(2, height=24, width=32, config=config)
    torch.nn.init.normal_(net.out.weight)
    images = torch.rand(5, 24, 32)
    actions, flipped = net(images), net(images.flip(-1))
    assert torch.allclose(flipped, actions * torch.tensor([-1.0, 1.0]), atol=1e-6)
    assert actions.abs().min() > 1e-4  # not trivially zero
    assert "mirror_signs" not in net.state_dict()  # the config decides it, not the weights
    with pytest.raises(ValueError, match="2 signs for 1 actions"):
        CNNPolicyNet(1, height=24, width=32, config=config)
    with pytest.raises(ValueError, match="mirror_signs must list"):
        NetworkConfig(mirror_signs=(0,))


@pytest.mark.parametrize("options", [{}, {"activation": "elu"}, {"layer_norm": True},
                                     {"layer_norm": True, "mirror_signs": (-1, 1)}])
def test_cnn_on_sparse_images_equals_its_dense_layers(options: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """Float64: on label images that are zero but for a few blobs, the CNN's sparse front (convolution and hidden
    layer at the active positions only) gives the dense layers' actions and parameter gradients to round-off,
    over three rollout-like uses in two backward windows, with a blank image among them; without autograd too.
    Above SPARSE_MAX_ACTIVE active positions the dense layers run."""
    from spnets_gym.policies import networks

    torch.manual_seed(3)
    dense_net = CNNPolicyNet(2, height=24, width=32, config=NetworkConfig(kind="cnn", **options)).double()
    torch.nn.init.normal_(dense_net.out.weight)
    sparse_net = copy.deepcopy(dense_net)
    images = torch.zeros(3, 4, 24, 32, dtype=torch.float64)  # (uses, B, H, W)
    images[0, :2, 3:6, 4:9] = 1.0
    images[1, 1:, 10:12, 20:31] = 1.0
    images[1, 3, 0, 0] = 1.0  # a corner: the one patch that covers it
    images[2, 2, 23, 31] = 1.0  # a pixel no stride-2 patch of a 24 × 32 image reaches: all positions blank

    def windows(net: CNNPolicyNet) -> list[torch.Tensor]:
        actions = []
        for uses in ((0, 1), (2,)):
            total = torch.zeros((), dtype=torch.float64)
            for k in uses:
                actions.append(net(images[k]))
                total = total + (actions[-1] * torch.tensor([1.0, -2.0], dtype=torch.float64)).sum()
            total.backward()
        return actions

    sparse_actions = windows(sparse_net)
    monkeypatch.setattr(networks, "SPARSE_MAX_ACTIVE", -1.0)  # every batch takes the dense layers
    dense_actions = windows(dense_net)
    for a, b in zip(sparse_actions, dense_actions):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    for (name, a), b in zip(sparse_net.named_parameters(), dense_net.parameters()):
        assert a.grad is not None, name
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-10, atol=1e-12, msg=name)
    monkeypatch.undo()
    with torch.no_grad():
        torch.testing.assert_close(sparse_net(images[1]), dense_actions[1].detach(), rtol=1e-12, atol=1e-12)
    assert sparse_net._hidden_from_active_positions(images[1].reshape(-1, 24, 32)) is not None
    assert sparse_net._hidden_from_active_positions(torch.rand(2, 24, 32, dtype=torch.float64)) is None


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cnn_on_cuda_equals_the_cpu_sparse_front() -> None:
    """On CUDA the CNN takes its dense layers; float64, its actions and gradients equal the CPU's sparse front."""
    torch.manual_seed(4)
    cpu = CNNPolicyNet(2, height=24, width=32, config=NetworkConfig(kind="cnn", layer_norm=True)).double()
    torch.nn.init.normal_(cpu.out.weight)
    gpu = copy.deepcopy(cpu).cuda()
    images = torch.zeros(3, 24, 32, dtype=torch.float64)
    images[:2, 3:6, 4:9] = 1.0
    for net, batch in ((cpu, images), (gpu, images.cuda())):
        net(batch).square().sum().backward()
    torch.testing.assert_close(gpu(images.cuda()).cpu(), cpu(images), rtol=1e-10, atol=1e-12)
    for a, b in zip(cpu.parameters(), gpu.parameters()):
        torch.testing.assert_close(b.grad.cpu(), a.grad, rtol=1e-10, atol=1e-12)
