"""Encoders, decoders and MLP heads of the world model and the behaviour networks (Dreamer-v1 shapes)."""

from itertools import islice

import gymnasium as gym
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

__all__ = ["ACTIVATIONS", "ConvDecoder", "ConvEncoder", "MlpDecoder", "MlpEncoder", "activation_class", "build_mlp"]

#: Activation classes by name (lower case, no underscores), for an ``activation_fn`` given as text (YAML, CLI).
ACTIVATIONS: dict[str, type[nn.Module]] = {
    **{
        cls.__name__.lower(): cls
        for cls in (
            nn.ELU, nn.ReLU, nn.LeakyReLU, nn.Tanh, nn.SiLU, nn.GELU, nn.SELU, nn.CELU, nn.Mish, nn.Sigmoid,
            nn.Softplus, nn.Softsign, nn.Hardtanh, nn.Hardswish, nn.ReLU6,
        )
    },
    "swish": nn.SiLU,
}  # fmt: skip

# Activations whose backward pass needs only their output, so they may overwrite their input.
_IN_PLACE_SAFE = (nn.ReLU, nn.ELU)


def activation_class(activation: type[nn.Module] | str) -> type[nn.Module]:
    """
    The activation class ``activation`` names: a ``torch.nn`` class as it is, or a name of :data:`ACTIVATIONS`
    (any case, with or without underscores or an ``nn.`` prefix: ``"elu"``, ``"leaky_relu"``, ``"nn.SiLU"``).

    :raises ValueError: For an unknown name, or anything else than a ``torch.nn.Module`` class.
    """
    names = ", ".join(ACTIVATIONS)
    if isinstance(activation, str):
        key = activation.strip().lower().removeprefix("torch.").removeprefix("nn.").replace("_", "")
        if key in ACTIVATIONS:
            return ACTIVATIONS[key]
        raise ValueError(
            f"activation_fn={activation!r} is not an activation: use one of {names}, or a torch.nn class such as nn.ELU"
        )
    if isinstance(activation, type) and issubclass(activation, nn.Module):
        return activation
    hint = f" (the class, not an instance: nn.{type(activation).__name__})" if isinstance(activation, nn.Module) else ""
    raise ValueError(
        f"activation_fn must be a torch.nn class such as nn.ELU{hint}, or one of the names {names}; got {activation!r}"
    )


def in_place(activation_fn: type[nn.Module]) -> nn.Module:
    """
    ``activation_fn()``, computed in place where its gradient needs only its output (ReLU, ELU).

    After a convolution this saves a fresh activation-sized tensor per layer (the convolution keeps its input, not its
    output, for the backward pass). Values are unchanged; so are ReLU's gradients, and ELU's up to rounding (they are
    computed from its output).
    """
    return activation_fn(inplace=True) if activation_fn in _IN_PLACE_SAFE else activation_fn()


def build_mlp(input_dim: int, hidden_sizes: list[int], output_dim: int, activation_fn: type[nn.Module]) -> nn.Sequential:
    """
    Dense layers ``input_dim → hidden_sizes… → output_dim`` with ``activation_fn`` between them.

    :param input_dim: Input width.
    :param hidden_sizes: Widths of the hidden layers (may be empty: a linear map).
    :param output_dim: Output width.
    :param activation_fn: Activation class, e.g. ``nn.ELU``.
    :return: The network, mapping ``(..., input_dim)`` to ``(..., output_dim)``.
    """
    layers: list[nn.Module] = []
    last = input_dim
    for width in hidden_sizes:
        layers += [nn.Linear(last, width), activation_fn()]
        last = width
    layers.append(nn.Linear(last, output_dim))
    return nn.Sequential(*layers)


class ConvEncoder(BaseFeaturesExtractor):
    """
    Dreamer-v1 image encoder: 4 convolutions with kernel 4 and stride 2, ``depth·(1, 2, 4, 8)`` channels,
    ReLU, flattened (1024 features for 64×64 inputs at depth 32). Inputs are images scaled to ``[0, 1]``
    (SB3's ``preprocess_obs``); the encoder centres them to ``[-0.5, 0.5]`` as Dreamer does.

    :param observation_space: A channel-first image ``Box`` ``(C, H, W)``.
    :param cnn_depth: Channels of the first convolution.
    :param activation_fn: Activation between convolutions.
    """

    def __init__(self, observation_space: gym.Space, cnn_depth: int = 32, activation_fn: type[nn.Module] = nn.ReLU):
        if not (isinstance(observation_space, spaces.Box) and len(observation_space.shape) == 3):
            raise ValueError(f"ConvEncoder needs a channel-first image Box (C, H, W), got {observation_space}")
        channels, height, width = observation_space.shape
        out_h, out_w = height, width
        for _ in range(4):
            out_h, out_w = (out_h - 4) // 2 + 1, (out_w - 4) // 2 + 1
        if out_h < 1 or out_w < 1:
            raise ValueError(f"Images of {height}x{width} are too small for the 4-layer ConvEncoder: use at least 48x48")
        features_dim = 8 * cnn_depth * out_h * out_w
        super().__init__(observation_space, features_dim)
        layers: list[nn.Module] = []
        in_channels = channels
        for multiplier in (1, 2, 4, 8):
            layers += [nn.Conv2d(in_channels, multiplier * cnn_depth, kernel_size=4, stride=2), in_place(activation_fn)]
            in_channels = multiplier * cnn_depth
        self.cnn = nn.Sequential(*layers, nn.Flatten())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """
        :param observations: ``(N, C, H, W)`` in ``[0, 1]``.
        :return: ``(N, features_dim)``, equal to ``self.cnn(observations - 0.5)``.
        """
        # The centring is folded into the first convolution's bias: with no padding every output sees a whole
        # kernel, so conv(x - 0.5) = conv(x) - 0.5 * (sum of the kernel's weights), and the images are not passed over again.
        first = self.cnn[0]
        centred_bias = first.bias - 0.5 * first.weight.sum(dim=(1, 2, 3))
        features = F.conv2d(observations, first.weight, centred_bias, stride=first.stride)
        for layer in islice(self.cnn, 1, None):  # the other layers, without building a sliced Sequential per call
            features = layer(features)
        return features


class MlpEncoder(BaseFeaturesExtractor):
    """
    Encoder of vector observations: an MLP on the flattened observation.

    :param observation_space: A ``Box`` observation space.
    :param hidden_sizes: Widths of the layers; the last one is the embedding size.
    :param activation_fn: Activation class.
    """

    def __init__(self, observation_space: gym.Space, hidden_sizes: list[int] | None = None, activation_fn=nn.ELU):
        hidden_sizes = [400, 400] if hidden_sizes is None else list(hidden_sizes)
        if not hidden_sizes:
            raise ValueError("MlpEncoder needs at least one hidden layer")
        super().__init__(observation_space, hidden_sizes[-1])
        input_dim = get_flattened_obs_dim(observation_space)
        self.mlp = nn.Sequential(
            nn.Flatten(), build_mlp(input_dim, hidden_sizes[:-1], hidden_sizes[-1], activation_fn), activation_fn()
        )

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """:param observations: ``(N, *obs_shape)``. :return: ``(N, features_dim)``."""
        return self.mlp(observations)


class ConvDecoder(nn.Module):
    """
    Dreamer-v1 image decoder: dense to ``32·depth`` features, then 4 transposed convolutions with kernels
    5, 5, 6, 6 and stride 2 (64×64 output; other sizes are resized bilinearly). It predicts the mean of a
    unit-variance Gaussian over the centred image in ``[-0.5, 0.5]``.

    :param feature_dim: Width of the model state ``[s, h]``.
    :param observation_shape: Channel-first image shape ``(C, H, W)``.
    :param cnn_depth: Channels of the last hidden transposed convolution.
    :param activation_fn: Activation class.
    """

    def __init__(self, feature_dim: int, observation_shape: tuple[int, ...], cnn_depth: int = 32, activation_fn=nn.ReLU):
        super().__init__()
        self.observation_shape = tuple(observation_shape)
        channels = observation_shape[0]
        self.dense = nn.Linear(feature_dim, 32 * cnn_depth)
        self.deconv = nn.Sequential(
            nn.ConvTranspose2d(32 * cnn_depth, 4 * cnn_depth, kernel_size=5, stride=2),
            activation_fn(),
            nn.ConvTranspose2d(4 * cnn_depth, 2 * cnn_depth, kernel_size=5, stride=2),
            activation_fn(),
            nn.ConvTranspose2d(2 * cnn_depth, cnn_depth, kernel_size=6, stride=2),
            activation_fn(),
            nn.ConvTranspose2d(cnn_depth, channels, kernel_size=6, stride=2),
        )

    def forward(self, features: th.Tensor) -> th.Tensor:
        """:param features: ``(N, feature_dim)``. :return: image means ``(N, C, H, W)``."""
        hidden = self.dense(features)[:, :, None, None]
        image = self.deconv(hidden)
        if image.shape[-2:] != self.observation_shape[-2:]:
            image = F.interpolate(image, size=self.observation_shape[-2:], mode="bilinear", align_corners=False)
        return image


class MlpDecoder(nn.Module):
    """
    Decoder of vector observations: an MLP predicting the mean of a unit-variance Gaussian.

    :param feature_dim: Width of the model state ``[s, h]``.
    :param observation_shape: Observation shape.
    :param hidden_sizes: Widths of the hidden layers.
    :param activation_fn: Activation class.
    """

    def __init__(self, feature_dim: int, observation_shape: tuple[int, ...], hidden_sizes: list[int], activation_fn=nn.ELU):
        super().__init__()
        self.observation_shape = tuple(observation_shape)
        self.mlp = build_mlp(feature_dim, hidden_sizes, int(th.tensor(observation_shape).prod()), activation_fn)

    def forward(self, features: th.Tensor) -> th.Tensor:
        """:param features: ``(N, feature_dim)``. :return: ``(N, *observation_shape)``."""
        return self.mlp(features).view(-1, *self.observation_shape)
