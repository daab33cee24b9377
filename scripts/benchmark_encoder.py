"""Milliseconds of the image encoder's forward and backward pass on a batch of preprocessed frames.

Compares, in one run and on one device, with the two taking turns in ``--rounds`` rounds (median reported):

- the baseline: the images centred in a pass of their own (``images - 0.5``), then the encoder's layers;
- ``ConvEncoder.forward``, which folds the centring into the first convolution's bias and so makes no such pass.

Both compute the same function; the script checks the features. The fold moves the centring of the first
convolution's weight gradient after the sum over positions, which rounds differently: the table gives the largest
error of that gradient, by each path in float32, relative to the exact one (the baseline in float64). The backward
pass gives gradients to the weights only, as in training (the images need none). Default shape: the pixel cartpole runs of
docs/benchmarks.md (16 sequences of 16 steps, 3 stacked 64×64 RGB frames, CNN depth 16).

Usage::

    python scripts/benchmark_encoder.py
    python scripts/benchmark_encoder.py --frames 2500 --channels 3 --cnn-depth 32 --threads 2
"""

import argparse
import copy

import numpy as np
import torch as th
from gymnasium import spaces

from benchmark_timing import add_timing_arguments, compare_ms
from sb3_dbd.torch_layers import ConvEncoder


def centred_then_layers(encoder: ConvEncoder, images: th.Tensor) -> th.Tensor:
    """The baseline: one pass over the images to centre them, then every layer of ``encoder.cnn``."""
    features = images - 0.5
    for layer in encoder.cnn:
        features = layer(features)
    return features


def gradient_errors(encoder: ConvEncoder, images: th.Tensor) -> tuple[float, float]:
    """
    Largest error of the first convolution's weight gradient, computed by ``ConvEncoder.forward`` and by the baseline
    in the encoder's precision, relative to the largest entry of the exact gradient (the baseline in float64).
    Every other gradient is the same computation in both. Raises if the features differ.
    """
    exact = copy.deepcopy(encoder).double()
    exact_grad = th.autograd.grad(centred_then_layers(exact, images.double()).sum(), exact.cnn[0].weight)[0]
    ours, baseline = encoder(images), centred_then_layers(encoder, images)
    if not th.allclose(ours, baseline, rtol=1e-4, atol=1e-5 * baseline.abs().max().item()):
        raise RuntimeError("ConvEncoder.forward does not equal the centred images' encoding")
    errors = []
    for features in (ours, baseline):
        grad = th.autograd.grad(features.sum(), encoder.cnn[0].weight)[0]
        errors.append(((grad.double() - exact_grad).abs().max() / exact_grad.abs().max()).item())
    return errors[0], errors[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=256, help="frames per batch (batch size × sequence length)")
    parser.add_argument("--channels", type=int, default=9, help="image channels (3 per stacked RGB frame)")
    parser.add_argument("--cnn-depth", type=int, default=16)
    add_timing_arguments(parser, repeats=5, rounds=3)
    args = parser.parse_args()

    th.set_num_threads(args.threads)
    th.manual_seed(0)
    space = spaces.Box(0, 255, (args.channels, 64, 64), np.uint8)
    encoder = ConvEncoder(space, cnn_depth=args.cnn_depth)
    shape = (args.frames, args.channels, 64, 64)
    print(f"CPU, {th.get_num_threads()} threads; torch {th.__version__}; images {shape}, CNN depth {args.cnn_depth}")
    print(f"{'layout':<15} {'baseline ms':>12} {'ConvEncoder ms':>15} {'speed-up':>9} {'conv1 grad error ours / base':>30}")
    for channels_last in (False, True):
        layout = th.channels_last if channels_last else th.contiguous_format
        encoder = encoder.to(memory_format=layout)
        images = th.rand(shape).contiguous(memory_format=layout)
        ours_error, baseline_error = gradient_errors(encoder, images)

        def baseline(encoder=encoder, images=images) -> None:
            centred_then_layers(encoder, images).sum().backward()

        def ours(encoder=encoder, images=images) -> None:
            encoder(images).sum().backward()

        base, fast = compare_ms(baseline, ours, args.repeats, args.rounds)
        name = "channels_last" if channels_last else "contiguous"
        errors = f"{ours_error:.1e} / {baseline_error:.1e}"
        print(f"{name:<15} {base:>12.1f} {fast:>15.1f} {base / fast:>8.2f}x {errors:>30}", flush=True)


if __name__ == "__main__":
    main()
