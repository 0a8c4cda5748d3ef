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
        noise: add uniform dequantisation noise in ``[0, 2**-bit_depth)``.

    Returns:
        A float32 tensor of the same shape.
    """
    if pixels.dtype != torch.uint8:
        raise TypeError(f"pixels must be uint8 (got {pixels.dtype}); store raw frames as uint8.")
    bins = 2**bit_depth
    out = torch.div(pixels, 2 ** (8 - bit_depth), rounding_mode="floor").float() / bins - 0.5
    if noise:
        out = out + torch.rand_like(out) / bins
    return out


def postprocess_pixels(pixels: torch.Tensor, bit_depth: int = 5) -> torch.Tensor:
    """Map preprocessed (or decoded) pixels in [-0.5, 0.5] back to ``uint8`` images."""
    bins = 2**bit_depth
    levels = torch.floor((pixels.detach().float() + 0.5) * bins).clamp(0, bins - 1)
    return (levels * 2 ** (8 - bit_depth)).to(torch.uint8)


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
        self.encoder = ObsEncoder(channels=channels, in_channels=in_channels)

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
    bf16 autocast on CPUs with AMX); the output is returned contiguous, in NCHW. The first
    transposed convolution acts on a 1x1 map, where it is exactly a matmul with its weight
    viewed as ``[in, out * k * k]``: it runs as one GEMM (measured on this CPU, batch 800:
    0.61 s fp32 / 0.73 s bf16 forward + backward as a convolution, several times that of the
    GEMM), with the same parameters and outputs.
    """

    def __init__(
        self,
        *,
        latent_dim: int,
        channels: int = 32,
        out_channels: int = 3,
        channels_last: bool = True,
    ):
        super().__init__()
        self.channels_last = channels_last
        self.decoder = ObsDecoder(
            channels=channels, latent_dim=latent_dim, out_channels=out_channels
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
        images = rest(images)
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
