import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from sb3_dbd.torch_layers import ConvEncoder, MlpEncoder, in_place


def _reference_encoding(encoder: ConvEncoder, images: th.Tensor) -> th.Tensor:
    """Dreamer's encoder written out: centre the images, then every layer of ``encoder.cnn`` in turn."""
    features = images - 0.5
    for layer in encoder.cnn:
        features = layer(features)
    return features


@pytest.mark.parametrize("channels", [3, 9])
def test_conv_encoder_centres_images_in_its_first_bias(channels):
    th.manual_seed(0)
    space = spaces.Box(0, 255, (channels, 64, 64), np.uint8)
    encoder = ConvEncoder(space, cnn_depth=4).double()
    images = th.rand(5, channels, 64, 64, dtype=th.float64)

    features = encoder(images)
    expected = _reference_encoding(encoder, images)

    assert features.shape == (5, encoder.features_dim) == (5, 8 * 4 * 2 * 2)
    th.testing.assert_close(features, expected, rtol=1e-10, atol=1e-10)
    # The gradients of the first convolution equal those of the centred images' convolution.
    first = encoder.cnn[0]
    grads = th.autograd.grad(features.square().sum(), (first.weight, first.bias))
    expected_grads = th.autograd.grad(expected.square().sum(), (first.weight, first.bias))
    for grad, expected_grad in zip(grads, expected_grads, strict=True):
        th.testing.assert_close(grad, expected_grad, rtol=1e-10, atol=1e-10)


def test_conv_encoder_first_layer_differs_from_an_uncentred_one():
    """The fold must subtract the centre: without it a grey image gives the plain convolution's output."""
    th.manual_seed(1)
    encoder = ConvEncoder(spaces.Box(0, 255, (3, 64, 64), np.uint8), cnn_depth=4).double()
    grey = th.full((1, 3, 64, 64), 0.5, dtype=th.float64)
    first = encoder.cnn[0]
    centred = F.conv2d(grey - 0.5, first.weight, first.bias, stride=2)  # the bias alone at every position
    th.testing.assert_close(centred, first.bias.view(1, -1, 1, 1).expand_as(centred))
    th.testing.assert_close(encoder(grey), encoder.cnn[1:](centred))


def test_conv_encoder_accepts_channels_last_input():
    th.manual_seed(2)
    encoder = ConvEncoder(spaces.Box(0, 255, (3, 64, 64), np.uint8), cnn_depth=4)
    images = th.rand(4, 3, 64, 64)
    th.testing.assert_close(encoder(images.contiguous(memory_format=th.channels_last)), encoder(images))


@pytest.mark.parametrize("activation_fn", [nn.ReLU, nn.ELU, nn.Tanh])
def test_conv_encoder_activations_in_place_give_the_same_values_and_gradients(activation_fn):
    th.manual_seed(3)
    encoder = ConvEncoder(spaces.Box(0, 255, (3, 64, 64), np.uint8), cnn_depth=4, activation_fn=activation_fn).double()
    activations = [layer for layer in encoder.cnn if isinstance(layer, activation_fn)]
    assert len(activations) == 4
    assert all(getattr(layer, "inplace", False) == (activation_fn is not nn.Tanh) for layer in activations)
    images = th.rand(3, 3, 64, 64, dtype=th.float64)

    def values_and_gradients():
        features = encoder(images)
        return [features, *th.autograd.grad(features.square().sum(), list(encoder.parameters()))]

    in_place_results = values_and_gradients()
    for layer in activations:
        layer.inplace = False
    # ReLU's results are identical; ELU's in-place gradient is computed from its output, equal up to rounding.
    tolerance = 0 if activation_fn is nn.ReLU else 1e-12
    for result, expected in zip(in_place_results, values_and_gradients(), strict=True):
        th.testing.assert_close(result, expected, rtol=tolerance, atol=tolerance)


def test_in_place_only_where_the_gradient_needs_only_the_output():
    assert in_place(nn.ReLU).inplace and in_place(nn.ELU).inplace
    assert not hasattr(in_place(nn.Tanh), "inplace") and not in_place(nn.SiLU).inplace


@pytest.mark.parametrize(
    "space, message",
    [
        (spaces.Box(0, 255, (3, 32, 32), np.uint8), "too small"),
        (spaces.Box(-1, 1, (6,), np.float32), "channel-first image Box"),
        (spaces.Discrete(3), "channel-first image Box"),
    ],
)
def test_conv_encoder_rejects_unusable_spaces(space, message):
    with pytest.raises(ValueError, match=message):
        ConvEncoder(space)


def test_mlp_encoder_shapes_and_empty_hidden_sizes():
    encoder = MlpEncoder(spaces.Box(-1, 1, (2, 3), np.float32), hidden_sizes=[8, 5])
    assert encoder(th.zeros(7, 2, 3)).shape == (7, 5)
    with pytest.raises(ValueError, match="at least one hidden layer"):
        MlpEncoder(spaces.Box(-1, 1, (3,), np.float32), hidden_sizes=[])
