"""Policy networks (paper appendix D.3) and :class:`NetworkPolicy`, which runs one on the envs' observations.

Two networks map an observation batch to actions ``(B, C)`` in ``(-1, 1)`` (a final ``tanh``):

- :class:`CNNPolicyNet`, the paper's policy on the ``160 × 120`` camera image: one convolution (10 kernels
  3 × 3, stride 2) → ReLU → linear 100 → ReLU → linear ``C`` → tanh (options: LayerNorm on the hidden layer, ELU
  for ReLU, equivariance to a left–right mirror). It takes the env's ``uint8``
  labels ``(B, H, W, 1)`` (0 / 255) or a float image ``(B, H, W)`` in ``[0, 1]`` (the differentiable soft
  image :meth:`~spnets_gym.scenes.base.Scene.soft_observe` that the analytic-gradient trainer feeds).
- :class:`MLPPolicyNet` on the ``obs_mode="state"`` vector ``(B, D)``.

:func:`build_network` picks one from a :class:`NetworkConfig` and the observation mode.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from spnets_gym.config import require_integers
from spnets_gym.policies.base import Policy
from spnets_gym.policies.deferred_linear import DeferredWeightLinear
from spnets_gym.scenes.base import SceneState

__all__ = ["NetworkConfig", "DeferredWeightLinear", "RunningNormalizer", "CNNPolicyNet", "MLPPolicyNet", "ValueNet",
           "build_network", "image_tensor", "NetworkPolicy", "health_metrics", "unhealthy_reason",
           "SATURATION_THRESHOLD"]


def require_widths(config: Any, name: str) -> None:
    """Check that field ``name`` of ``config`` lists hidden layer widths, each an integer (not a bool) ``>= 1``.

    The elementwise twin of :func:`~spnets_gym.config.require_integers` for a ``tuple[int, ...]`` field
    (:class:`NetworkConfig`'s ``mlp_hidden``, the critic's ``hidden``); raises
    ``ValueError("<Class>.<field> must be integers >= 1, got ...")``.
    """
    widths = getattr(config, name)
    if any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in widths):
        raise ValueError(f"{type(config).__name__}.{name} must be integers >= 1, got {widths!r}")


#: The CNN's nonlinearities by name (``NetworkConfig.activation``).
ACTIVATIONS = {"relu": torch.relu, "elu": nn.functional.elu}
#: On CPU the CNN computes its convolution and hidden layer from the active positions only (those whose patch
#: holds a nonzero pixel in some image of the batch) while they are at most this fraction of all positions, and
#: densely above it. Both give the same values and gradients (to round-off). Images with autograd (the soft image
#: with ``observation_gradient``) always take the dense layers, as the image's gradient is wanted at every pixel;
#: so do other devices (the active positions' count would synchronise with the host at every call).
SPARSE_MAX_ACTIVE = 0.5

#: ``|pre-tanh output|`` above which an action counts as saturated (``|tanh| > 0.995``: its gradient is < 1 %).
SATURATION_THRESHOLD = 3.0


@dataclass(frozen=True)
class NetworkConfig:
    """The policy network.

    Attributes:
        kind: ``"cnn"`` (images), ``"mlp"`` (state vectors) or ``"auto"`` (cnn for ``obs_mode="pixels"``, mlp
            for ``"state"``).
        conv_channels: kernels of the convolution (paper: 10).
        conv_kernel: kernel size [px] (paper: 3).
        conv_stride: stride [px] (paper: 2).
        cnn_hidden: units of the hidden linear layer of the CNN (paper: 100).
        mlp_hidden: hidden layer widths of the MLP.
        init_scale: gain of the last layer's initial weights (small: the policy starts near zero action).
        activation: CNN only: the nonlinearity after the convolution and the hidden layer: ``"relu"`` (the
            paper) or ``"elu"`` (its gradient is never exactly zero; on the main job it trained worse than ReLU
            with LayerNorm, ``docs/learning.md``).
        layer_norm: CNN only: normalise the hidden layer's 100 pre-activations per image (LayerNorm, as SAPO's
            networks) before the nonlinearity. With the paper's ReLU and Adam at 1e-3, the 47,110-input hidden
            layer loses its units (a step that makes a unit negative on every image kills it for good; one seed
            of the main job lost all 100, ``docs/learning.md``); after the normalisation each image has zero
            mean pre-activation over the units, so some are always active.
        mirror_signs: CNN only: make the policy equivariant to the scene's left–right mirror: action ``k`` is
            multiplied by ``mirror_signs[k]`` (±1) when the image is flipped left–right, by construction,
            ``π(I) = tanh(½ (f(I) + s ⊙ f(flip I)))``. Catching: ``[-1]`` — mirroring the scene about the
            camera's axis (which follows the target cup) swaps the CCW and CW sequences and negates the cup's x
            velocity, so a policy trained on CCW acts as its mirror image on CW. ``None``: no constraint (the
            paper). Costs a second pass of the network over the flipped images.
        normalize_observations: MLP only: standardise the state vector with running statistics
            (:class:`RunningNormalizer`; the trainer updates them, a saved network keeps them).
    """

    kind: Literal["auto", "cnn", "mlp"] = "auto"
    conv_channels: int = 10
    conv_kernel: int = 3
    conv_stride: int = 2
    cnn_hidden: int = 100
    mlp_hidden: tuple[int, ...] = (64, 64)
    init_scale: float = 0.01
    activation: Literal["relu", "elu"] = "relu"
    layer_norm: bool = False
    mirror_signs: tuple[int, ...] | None = None
    normalize_observations: bool = False

    def __post_init__(self) -> None:
        require_integers(self, ("conv_channels", "conv_kernel", "conv_stride", "cnn_hidden"), minimum=1)
        require_widths(self, "mlp_hidden")
        if not (isinstance(self.init_scale, (int, float)) and self.init_scale > 0):
            raise ValueError(f"NetworkConfig.init_scale must be a number > 0, got {self.init_scale!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"NetworkConfig.activation must be one of {tuple(ACTIVATIONS)}, got {self.activation!r}")
        if not isinstance(self.layer_norm, bool):
            raise ValueError(f"NetworkConfig.layer_norm must be true or false, got {self.layer_norm!r}")
        if self.mirror_signs is not None and (
                not self.mirror_signs or any(s not in (-1, 1) or isinstance(s, bool) for s in self.mirror_signs)):
            raise ValueError(f"NetworkConfig.mirror_signs must list +1 or -1 per action, got {self.mirror_signs!r}")
        if not isinstance(self.normalize_observations, bool):
            raise ValueError(f"NetworkConfig.normalize_observations must be true or false, got "
                             f"{self.normalize_observations!r}")


class RunningNormalizer(nn.Module):
    """``(x − mean) / sqrt(max(var, eps))`` clipped to ``±clip``, with running statistics of what :meth:`update` saw.

    The statistics are buffers (saved with the owning network's ``state_dict``) merged batch by batch
    (Chan et al.'s parallel variance); before the first update the map is the identity within ``±clip``.
    Between updates the map is affine with fixed coefficients (gradients flow through it).

    Args:
        dim: ``D``, the feature count.
        clip: bound of the standardised values.
        eps: floor of the variance (a constant feature stays finite).
    """

    def __init__(self, dim: int, *, clip: float = 10.0, eps: float = 1e-8) -> None:
        super().__init__()
        self.clip, self.eps = float(clip), float(eps)
        self.register_buffer("mean", torch.zeros(int(dim)))
        self.register_buffer("var", torch.ones(int(dim)))
        self.register_buffer("count", torch.zeros(()))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Merge the rows of ``x`` ``(..., D)`` into the statistics."""
        x = x.detach().reshape(-1, self.mean.shape[0]).to(torch.float64)
        n = float(x.shape[0])
        if n == 0:
            return
        count, mean, var = float(self.count), self.mean.double(), self.var.double()
        batch_mean, batch_var = x.mean(0), x.var(0, unbiased=False)
        total = count + n
        delta = batch_mean - mean
        merged_mean = mean + delta * (n / total)
        merged_var = (var * count + batch_var * n + delta * delta * (count * n / total)) / total
        self.mean.copy_(merged_mean)
        self.var.copy_(merged_var)
        self.count.fill_(total)

    def forward(self, x: Tensor) -> Tensor:
        """Standardised ``x`` ``(..., D)``."""
        scale = self.var.clamp_min(self.eps).rsqrt()
        return ((x - self.mean) * scale).clamp(-self.clip, self.clip)


def image_tensor(image: Any, *, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> Tensor:
    """A float image batch ``(B, H, W)`` in ``[0, 1]`` from the env's labels or a float image.

    Args:
        image: ``uint8`` labels ``(B, H, W, 1)`` or ``(B, H, W)`` with 0 / 255 (NumPy or torch), or a float
            image ``(B, H, W)`` (or ``(B, H, W, 1)``) already in ``[0, 1]`` (kept as is, autograd included).

    Raises:
        ValueError: not 3-D or 4-D with one channel.
    """
    tensor = torch.as_tensor(image, device=device)
    if tensor.dim() == 4:
        if tensor.shape[-1] != 1:
            raise ValueError(f"image batch must be (B, H, W) or (B, H, W, 1), got {tuple(tensor.shape)}")
        tensor = tensor[..., 0]
    if tensor.dim() != 3:
        raise ValueError(f"image batch must be (B, H, W) or (B, H, W, 1), got {tuple(tensor.shape)}")
    if tensor.dtype == torch.uint8:
        return tensor.to(dtype) / 255.0
    return tensor.to(dtype)


class CNNPolicyNet(nn.Module):
    """The paper's image policy: conv(10, 3 × 3, stride 2) → ReLU → linear 100 → ReLU → linear C → tanh.

    Args:
        action_dim: ``C``, the action size.
        height: image height ``H`` [px] (the camera's; paper 120).
        width: image width ``W`` [px] (paper 160).
        config: layer sizes (:class:`NetworkConfig`).

    Shapes: input ``(B, H, W)`` float in ``[0, 1]`` or ``(B, H, W, 1)`` uint8 0/255 → conv features
    ``(B, 10, H', W')`` with ``H' = ⌊(H − 3) / 2⌋ + 1`` (59 for 120) and ``W' = ⌊(W − 3) / 2⌋ + 1`` (79 for
    160) → ``(B, 100)`` → actions ``(B, C)`` in ``(-1, 1)``.
    """

    def __init__(self, action_dim: int, *, height: int = 120, width: int = 160,
                 config: NetworkConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else NetworkConfig(kind="cnn")
        self.action_dim, self.height, self.width = int(action_dim), int(height), int(width)
        k, s = config.conv_kernel, config.conv_stride
        if height < k or width < k:
            raise ValueError(f"image {width} × {height} px is smaller than the {k} × {k} kernel")
        self.conv = nn.Conv2d(1, config.conv_channels, kernel_size=k, stride=s)
        self.feature_shape = (config.conv_channels, (height - k) // s + 1, (width - k) // s + 1)
        features = int(np.prod(self.feature_shape))
        self.hidden = DeferredWeightLinear(features, config.cnn_hidden)  # called at every rollout step
        # No affine part: the next layer's weights and bias can do what LayerNorm's gain and shift would.
        self.norm = nn.LayerNorm(config.cnn_hidden, elementwise_affine=False) if config.layer_norm else None
        self.activation = ACTIVATIONS[config.activation]
        self.out = nn.Linear(config.cnn_hidden, self.action_dim)
        _small_last_layer(self.out, config.init_scale)
        if config.mirror_signs is not None and len(config.mirror_signs) != self.action_dim:
            raise ValueError(f"NetworkConfig.mirror_signs has {len(config.mirror_signs)} signs for "
                             f"{self.action_dim} actions")
        signs = None if config.mirror_signs is None else torch.tensor(config.mirror_signs, dtype=torch.float32)
        self.register_buffer("mirror_signs", signs, persistent=False)

    def _hidden_and_output(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """The hidden layer's pre-activations ``(B, hidden)`` and the pre-tanh outputs ``(B, C)``."""
        x = image_tensor(image, dtype=self.conv.weight.dtype, device=self.conv.weight.device)
        if tuple(x.shape[1:]) != (self.height, self.width):
            raise ValueError(f"CNNPolicyNet expects images (B, {self.height}, {self.width}), got {tuple(x.shape)}")
        if self.mirror_signs is not None:  # the image and its left-right flip in one batch
            x = torch.cat([x, x.flip(-1)])
        sparse = x.device.type == "cpu" and not x.requires_grad and isinstance(self.hidden, DeferredWeightLinear)
        hidden = self._hidden_from_active_positions(x) if sparse else None
        if hidden is None:
            hidden = self.hidden(self.activation(self.conv(x[:, None])).flatten(1))
        if self.norm is not None:
            hidden = self.norm(hidden)
        output = self.out(self.activation(hidden))
        if self.mirror_signs is not None:
            direct, flipped = output.chunk(2)
            output = 0.5 * (direct + self.mirror_signs.to(output) * flipped)
        return hidden, output

    def _hidden_from_active_positions(self, x: Tensor) -> Tensor | None:
        """The hidden layer's pre-activations ``(B, hidden)`` from the convolution at the positions whose patch
        holds a nonzero pixel in some image of the batch (:meth:`DeferredWeightLinear.forward_sparse`: elsewhere
        a feature is ``activation(conv bias)``), or ``None`` where more than :data:`SPARSE_MAX_ACTIVE` of the
        positions are active (the dense layers are then as fast). ``x``: images ``(B, H, W)`` without autograd."""
        channels, rows, columns = self.feature_shape
        kernel, stride = self.conv.kernel_size, self.conv.stride
        touched = nn.functional.max_pool2d(x.any(0)[None, None].to(x.dtype), kernel, stride)
        index = touched.flatten().nonzero().squeeze(1)  # (P_a,) of the rows · columns positions
        if index.numel() > SPARSE_MAX_ACTIVE * rows * columns:
            return None
        top_left = (index // columns) * (stride[0] * self.width) + (index % columns) * stride[1]  # (P_a,) pixels
        offsets = (torch.arange(kernel[0], device=x.device)[:, None] * self.width
                   + torch.arange(kernel[1], device=x.device)).flatten()  # (k·k,) in unfold's order
        patches = x.flatten(1)[:, offsets[:, None] + top_left]  # (B, k·k, P_a), as unfold's at the active positions
        weight, bias = self.conv.weight, self.conv.bias
        active = self.activation(weight.view(channels, -1) @ patches + bias[:, None])  # (B, channels, P_a)
        return self.hidden.forward_sparse(active, index, self.activation(bias))

    def forward(self, image: Tensor) -> Tensor:
        """Actions ``(B, C)`` in ``(-1, 1)`` from an image batch (see the class docstring for the shapes)."""
        return torch.tanh(self._hidden_and_output(image)[1])

    @torch.no_grad()
    def activity(self, image: Tensor) -> dict[str, float]:
        """How much of the network still passes a gradient on an image batch (the trainers' health metrics).

        Returns ``dead_units``: the fraction of hidden units whose pre-activation is ≤ 0 on every image of the
        batch (a ReLU unit then passes no gradient; all of them dead: the policy is a constant and stays one),
        and ``saturated_actions``: the fraction of action entries with ``|pre-tanh| >`` :data:`SATURATION_THRESHOLD`.
        """
        hidden, output = self._hidden_and_output(image)
        return {"dead_units": float((hidden <= 0).all(dim=0).to(torch.float64).mean()),
                "saturated_actions": _saturated(output)}


class MLPPolicyNet(nn.Module):
    """A state-vector policy: ``(B, D)`` → [linear → tanh] × len(hidden) → linear C → tanh → ``(B, C)`` in ``(-1, 1)``.

    Args:
        observation_dim: ``D``, the state vector's size.
        action_dim: ``C``.
        config: hidden widths (:class:`NetworkConfig`).
    """

    def __init__(self, observation_dim: int, action_dim: int, *, config: NetworkConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else NetworkConfig(kind="mlp")
        self.observation_dim, self.action_dim = int(observation_dim), int(action_dim)
        layers: list[nn.Module] = []
        width = self.observation_dim
        for hidden in config.mlp_hidden:
            layers += [nn.Linear(width, hidden), nn.Tanh()]
            width = hidden
        self.body = nn.Sequential(*layers)
        self.out = nn.Linear(width, self.action_dim)
        _small_last_layer(self.out, config.init_scale)
        self.normalizer = RunningNormalizer(self.observation_dim) if config.normalize_observations else None

    def forward(self, observation: Tensor) -> Tensor:
        """Actions ``(B, C)`` in ``(-1, 1)`` from state vectors ``(B, D)``."""
        x = torch.as_tensor(observation, dtype=self.out.weight.dtype, device=self.out.weight.device)
        if x.dim() != 2 or x.shape[1] != self.observation_dim:
            raise ValueError(f"MLPPolicyNet expects (B, {self.observation_dim}), got {tuple(x.shape)}")
        if self.normalizer is not None:
            x = self.normalizer(x)
        return torch.tanh(self.out(self.body(x)))

    @torch.no_grad()
    def activity(self, observation: Tensor) -> dict[str, float]:
        """The trainers' health metrics on a batch ``(B, D)`` (see :meth:`CNNPolicyNet.activity`).

        ``dead_units`` here is the fraction of hidden tanh units saturated (``|pre-activation| >``
        :data:`SATURATION_THRESHOLD`) on every observation of the batch; ``saturated_actions`` as for the CNN.
        """
        x = torch.as_tensor(observation, dtype=self.out.weight.dtype, device=self.out.weight.device)
        if self.normalizer is not None:
            x = self.normalizer(x)
        stuck: list[Tensor] = []
        for layer in self.body:
            x = layer(x)
            if isinstance(layer, nn.Linear):  # the pre-activations of the tanh that follows
                stuck.append((x.abs() > SATURATION_THRESHOLD).all(dim=0))
        dead = float(torch.cat(stuck).to(torch.float64).mean()) if stuck else 0.0
        return {"dead_units": dead, "saturated_actions": _saturated(self.out(x))}


class ValueNet(nn.Module):
    """A state-value critic: ``(B, D)`` state vectors → [linear → tanh] × len(hidden) → linear 1 → ``(B,)``.

    Unbounded output (a cost-to-go in the loss's units); used by the APG trainer's SHAC-style tail.

    Args:
        observation_dim: ``D``, the state vector's size.
        hidden: hidden layer widths.
    """

    def __init__(self, observation_dim: int, hidden: tuple[int, ...] = (64, 64)) -> None:
        super().__init__()
        self.observation_dim = int(observation_dim)
        layers: list[nn.Module] = []
        width = self.observation_dim
        for units in hidden:
            layers += [nn.Linear(width, units), nn.Tanh()]
            width = units
        self.body = nn.Sequential(*layers)
        self.out = nn.Linear(width, 1)

    def forward(self, observation: Tensor) -> Tensor:
        """Values ``(B,)`` of state vectors ``(B, D)``."""
        if observation.dim() != 2 or observation.shape[1] != self.observation_dim:
            raise ValueError(f"ValueNet expects (B, {self.observation_dim}), got {tuple(observation.shape)}")
        return self.out(self.body(observation))[:, 0]


def health_metrics(network: nn.Module, observation: Tensor | None) -> dict[str, float]:
    """``train/dead_units`` and ``train/saturated_actions`` of ``network`` on an observation batch (``activity``).

    The trainers log them every update: the fraction of hidden units that pass no gradient on any of the
    observations, and of action entries whose tanh is saturated (:meth:`CNNPolicyNet.activity`). Empty for a
    network without ``activity`` or no observation.
    """
    activity = getattr(network, "activity", None)
    if activity is None or observation is None:
        return {}
    return {f"train/{key}": value for key, value in activity(observation).items()}


def unhealthy_reason(health: Mapping[str, float]) -> str:
    """Why a policy with these :func:`health_metrics` cannot learn (every hidden unit dead, every action
    saturated), or ``""``."""
    if health.get("train/dead_units", 0.0) >= 1.0:
        return "every hidden unit is dead (inactive on every observation of the batch)"
    if health.get("train/saturated_actions", 0.0) >= 1.0:
        return "every action is saturated (|tanh| > 0.995)"
    return ""


def _saturated(pre_tanh: Tensor) -> float:
    """The fraction of entries of ``pre_tanh`` beyond :data:`SATURATION_THRESHOLD` in magnitude."""
    return float((pre_tanh.abs() > SATURATION_THRESHOLD).to(torch.float64).mean())


def _small_last_layer(layer: nn.Linear, scale: float) -> None:
    # Brax and SB3 start policies near the zero action: large initial outputs saturate tanh (zero gradient).
    nn.init.orthogonal_(layer.weight, gain=scale)
    nn.init.zeros_(layer.bias)


def build_network(config: NetworkConfig, obs_mode: str, *, action_dim: int, observation_dim: int | None = None,
                  image_size: tuple[int, int] | None = None) -> nn.Module:
    """The network of ``config`` for an env of observation mode ``obs_mode``.

    Args:
        config: the network settings (``kind="auto"``: CNN for pixels, MLP for state).
        obs_mode: ``"pixels"`` or ``"state"`` (``"dict"`` is not supported by these networks).
        action_dim: ``C``.
        observation_dim: ``D`` (MLP).
        image_size: ``(width, height)`` [px] (CNN).
    """
    kind = config.kind
    if kind == "auto":
        if obs_mode not in ("pixels", "state"):
            raise ValueError(f"network kind 'auto' needs obs_mode 'pixels' or 'state', got {obs_mode!r}")
        kind = "cnn" if obs_mode == "pixels" else "mlp"
    if kind == "cnn":
        if obs_mode != "pixels":
            raise ValueError(f"a CNN policy needs obs_mode 'pixels', got {obs_mode!r}")
        if config.normalize_observations:
            raise ValueError("NetworkConfig.normalize_observations standardises state vectors: it needs the MLP "
                             "(obs_mode 'state'), not the CNN")
        width, height = image_size if image_size is not None else (160, 120)
        return CNNPolicyNet(action_dim, height=height, width=width, config=config)
    if obs_mode != "state":
        raise ValueError(f"an MLP policy needs obs_mode 'state', got {obs_mode!r}")
    if config.activation != "relu" or config.layer_norm or config.mirror_signs is not None:
        raise ValueError("NetworkConfig.activation, layer_norm and mirror_signs shape the CNN (obs_mode 'pixels'); "
                         "the MLP's hidden layers are tanh")
    if observation_dim is None:
        raise ValueError("an MLP policy needs observation_dim")
    return MLPPolicyNet(observation_dim, action_dim, config=config)


class NetworkPolicy(Policy):
    """A policy network as a :class:`~spnets_gym.policies.base.Policy` over the envs' observations.

    :meth:`act` converts what the env (or :func:`~spnets_gym.policies.evaluate.evaluate`) gives — NumPy
    ``uint8`` labels ``(B, H, W, 1)`` or ``float32`` state vectors ``(B, D)`` — into tensors on the
    network's device and returns actions ``(B, C)`` float32 in ``[-1, 1]`` (no gradient).

    Args:
        network: a :class:`CNNPolicyNet` or :class:`MLPPolicyNet` (or any module with that contract).
        name: the policy's name in tables.
    """

    def __init__(self, network: nn.Module, *, name: str = "network") -> None:
        self.network = network
        self.name = name

    def act(self, observation: Any, state: SceneState) -> np.ndarray:
        with torch.no_grad():
            actions = self.network(self.observation_tensor(observation))
        return actions.clamp(-1.0, 1.0).cpu().numpy().astype(np.float32)

    def observation_tensor(self, observation: Any) -> Tensor:
        """The network's input tensor from an env observation batch."""
        parameter = next(self.network.parameters())
        if isinstance(self.network, CNNPolicyNet):
            return image_tensor(observation, dtype=parameter.dtype, device=parameter.device)
        return torch.as_tensor(np.asarray(observation), dtype=parameter.dtype, device=parameter.device)
