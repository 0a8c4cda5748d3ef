"""Observation encoders, decoders and the PlaNet bit-depth pixel preprocessing.

System 1 encodes 64x64 pixels with TorchRL's Dreamer-v1 ``ObsEncoder`` (1024 features) and
decodes them with ``ObsDecoder``; vector observations use TorchRL ``MLP``s. Pixels are stored as
``uint8`` and preprocessed as in PlaNet (Hafner et al., 2019): quantised to ``bit_depth`` bits,
centred to [-0.5, 0.5] and dequantised with uniform noise. The decoder predicts in that space.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F
from torchrl.modules import MLP, ObsDecoder, ObsEncoder


def preprocess_pixels(pixels: torch.Tensor, bit_depth: int = 5, noise: bool = True) -> torch.Tensor:
    """Quantise ``uint8`` pixels to ``bit_depth`` bits and centre them to [-0.5, 0.5].

    Args:
        pixels: ``uint8`` images (any leading shape).
        bit_depth: number of bits kept (PlaNet: 5).
        noise: add uniform dequantisation noise in ``[0, 2**-bit_depth]`` (the upper end
            only by float rounding).

    Returns:
        A float32 tensor of the same shape.
    """
    if pixels.dtype != torch.uint8:
        raise TypeError(f"pixels must be uint8 (got {pixels.dtype}); store raw frames as uint8.")
    levels = (pixels >> (8 - bit_depth)).float()  # floor(p / 2^(8 - bit_depth))
    if noise:
        levels.add_(torch.rand_like(levels))
    return levels.mul_(2.0**-bit_depth).sub_(0.5)


def postprocess_pixels(pixels: torch.Tensor, bit_depth: int = 5) -> torch.Tensor:
    """Map preprocessed (or decoded) pixels in [-0.5, 0.5] back to ``uint8`` images."""
    bins = 2**bit_depth
    levels = torch.floor((pixels.detach().float() + 0.5) * bins).clamp(0, bins - 1)
    return (levels * 2 ** (8 - bit_depth)).to(torch.uint8)


def subpixel_conv_transpose2d(
    images: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: int
) -> torch.Tensor:
    """``conv_transpose2d(images, weight, bias, stride)`` as a convolution and a pixel shuffle.

    A transposed convolution of stride ``s`` writes output phase ``(p, q)`` (row ``s a + p``,
    column ``s b + q``) from the kernel taps ``weight[..., p::s, q::s]`` only, each a plain
    correlation of the input with that sub-kernel flipped. All ``s²`` phases are one
    convolution with ``s² · out`` channels (``k / s`` taps, ``k / s - 1`` zeros of padding),
    interleaved by :func:`torch.nn.functional.pixel_shuffle` ("sub-pixel convolution", Shi et
    al., 2016). Exact for no padding, output padding, dilation or groups and a kernel ``k`` that
    is a multiple of ``s``: ``(H - 1) s + k`` rows out, as the transposed convolution.

    Args:
        images: ``[N, in, H, W]``.
        weight: the transposed convolution's ``[in, out, k, k]`` weight.
        bias: its ``[out]`` bias or ``None``.
        stride: ``s``.
    """
    in_channels, out_channels, k, _ = weight.shape
    taps = k // stride
    # weight[i, o, p + s t, q + s u] -> kernel[(o, p, q), i, taps - 1 - t, taps - 1 - u]
    kernel = weight.view(in_channels, out_channels, taps, stride, taps, stride)
    kernel = kernel.permute(1, 3, 5, 0, 2, 4).flip(4, 5)
    kernel = kernel.reshape(out_channels * stride * stride, in_channels, taps, taps)
    if bias is not None:
        bias = bias.repeat_interleave(stride * stride)
    return F.pixel_shuffle(F.conv2d(images, kernel, bias, padding=taps - 1), stride)


def _is_subpixel_exact(layer: nn.Module) -> bool:
    """A square ``ConvTranspose2d`` that :func:`subpixel_conv_transpose2d` computes exactly."""
    if not isinstance(layer, nn.ConvTranspose2d):
        return False
    (kh, kw), (sh, sw) = layer.kernel_size, layer.stride
    plain = (layer.padding, layer.output_padding, layer.dilation, layer.groups)
    return kh == kw and sh == sw and kh % sh == 0 and plain == ((0, 0), (0, 0), (1, 1), 1)


def _relus_in_place(module: nn.Module) -> nn.Module:
    """Make ``module``'s ``nn.ReLU`` s write in place.

    Each ReLU of TorchRL's ``ObsEncoder`` / ``ObsDecoder`` reads the fresh output of a
    convolution, a ``Linear`` or the decoder's first-layer add, none of whose backward needs
    that output, and a ReLU's own backward reads its result: the values and gradients are
    unchanged (tests compare them with TorchRL's modules). It spares a feature-map-sized
    allocation per layer.
    """
    for layer in module.modules():
        if isinstance(layer, nn.ReLU):
            layer.inplace = True
    return module


class PixelEncoder(nn.Module):
    """Bit-depth preprocessing followed by TorchRL's Dreamer-v1 convolutional encoder.

    Args:
        bit_depth: bits kept by :func:`preprocess_pixels`.
        channels: width of the first convolution (Dreamer-v1: 32, giving a 1024 embedding).
        in_channels: image channels.
        channels_last: run the convolutions in NHWC memory layout (faster under bf16
            autocast on CPUs with AMX; same values).

    Returns (forward):
        ``(embedding, target)``: the ``[..., 1024]`` embedding and the preprocessed image that
        the decoder must reconstruct.
    """

    def __init__(
        self,
        *,
        bit_depth: int = 5,
        channels: int = 32,
        in_channels: int = 3,
        channels_last: bool = True,
    ):
        super().__init__()
        self.bit_depth = bit_depth
        self.channels_last = channels_last
        self.encoder = _relus_in_place(ObsEncoder(channels=channels, in_channels=in_channels))

    def forward(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        target = preprocess_pixels(pixels, self.bit_depth, noise=self.training)
        images = target.reshape(-1, *target.shape[-3:])
        if self.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        embedding = self.encoder(images)
        return embedding.reshape(*target.shape[:-3], -1), target


class PixelDecoder(nn.Module):
    """TorchRL's Dreamer-v1 transposed-convolution decoder from ``cat(state, belief)``.

    With ``channels_last`` the transposed convolutions run in NHWC memory layout (faster under
    bf16 autocast on CPUs with AMX); the output is returned contiguous, in NCHW. Two exact
    rewrites of TorchRL's layers, with the same parameters and outputs:

    - the first transposed convolution acts on a 1x1 map, where it is a matmul with its weight
      viewed as ``[in, out * k * k]``: it runs as one GEMM (measured on this CPU, batch 800:
      0.61 s fp32 / 0.73 s bf16 forward + backward as a convolution, several times that of the
      GEMM);
    - with ``subpixel``, a transposed convolution whose kernel is a multiple of its stride
      (Dreamer-v1's two 6x6, stride-2 layers) runs as :func:`subpixel_conv_transpose2d`: a
      plain convolution and a pixel shuffle, no tap wasted (fp32, one thread, 16x50 frames:
      forward + backward 1.94 s against 2.11 s without, TorchRL's ``ObsDecoder`` 3.50 s;
      ``python benchmarks/bench_decoder.py --threads 1``).
    """

    def __init__(
        self,
        *,
        latent_dim: int,
        channels: int = 32,
        out_channels: int = 3,
        channels_last: bool = True,
        subpixel: bool = True,
    ):
        super().__init__()
        self.channels_last = channels_last
        self.subpixel = subpixel
        self.decoder = _relus_in_place(
            ObsDecoder(channels=channels, latent_dim=latent_dim, out_channels=out_channels)
        )
        first = self.decoder.decoder[0]
        plain = (first.padding, first.output_padding, first.dilation, first.groups)
        if not isinstance(first, nn.ConvTranspose2d) or plain != ((0, 0), (0, 0), (1, 1), 1):
            raise TypeError(
                "PixelDecoder expects TorchRL's ObsDecoder to start with a plain ConvTranspose2d, "
                f"got {first}."
            )

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        latent = self.decoder.state_to_latent(torch.cat([state, belief], dim=-1))
        first, rest = self.decoder.decoder[0], self.decoder.decoder[1:]
        _, out_channels, height, width = first.weight.shape
        images = F.linear(latent.reshape(-1, latent.shape[-1]), first.weight.flatten(1).t())
        images = images.view(-1, out_channels, height, width)
        images = images + first.bias.to(images.dtype)[:, None, None]
        if self.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        for layer in rest:
            if self.subpixel and _is_subpixel_exact(layer):
                images = subpixel_conv_transpose2d(
                    images, layer.weight, layer.bias, layer.stride[0]
                )
            else:
                images = layer(images)
        return images.contiguous().reshape(*latent.shape[:-1], *images.shape[-3:])


class VectorEncoder(nn.Module):
    """MLP encoder for vector observations; the target is the observation itself."""

    def __init__(self, obs_dim: int, *, embedding_dim: int, hidden_dim: int, depth: int = 2):
        super().__init__()
        self.mlp = MLP(
            in_features=obs_dim,
            out_features=embedding_dim,
            depth=depth,
            num_cells=hidden_dim,
            activation_class=nn.ELU,
        )

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.mlp(observation), observation


class VectorDecoder(nn.Module):
    """MLP decoder from ``cat(state, belief)`` to a vector observation."""

    def __init__(self, obs_dim: int, *, latent_dim: int, hidden_dim: int, depth: int = 2):
        super().__init__()
        self.mlp = MLP(
            in_features=latent_dim,
            out_features=obs_dim,
            depth=depth,
            num_cells=hidden_dim,
            activation_class=nn.ELU,
        )

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([state, belief], -1))
