"""CrowdSurfer's VQ-VAE over Bernstein coefficients (the sizes of its public code).

    vq = VQVAE(VQVAEConfig())
    out = vq(xi)                       # xi (B, 2, 11) metres, ego frame -> VQOutput (reconstruction, codes, losses)
    xi_hat = vq.decode_codes(codes)    # codes (B, 96) long -> (B, 2, 11)

Encoder: 12 Conv1d layers (2 -> 96 -> ... -> 96 channels, kernel 11, 'same' padding, BatchNorm, ReLU) over the 11
control points, then one Linear 11 -> 4 applied to every channel: 96 latent vectors of dimension 4. Each is
replaced by its nearest of 64 codebook vectors (straight-through gradient). Decoder: the 96 x 4 quantised vectors
flattened (384) -> MLP of 4 Linear(1024) + BatchNorm + ReLU layers -> Linear 22 -> (2, 11).
The input is the coefficients with the first control point subtracted (c0 = 0: every trajectory starts at the
robot); `decode_codes` returns coefficients starting at the origin too.

Loss (`vq_loss`): MSE between the 50 positions of the reconstruction and of the input (m^2), plus 1e-5 times
the VQ terms ||sg(z_e) - e||^2 + 0.2 ||z_e - sg(e)||^2. The public code passes the straight-through tensor as the
"quantised" vector, so its codebook term has no gradient and its codebook never moves from the initialisation;
here the codebook term sees the codebook vectors themselves. The public decoder ends in two Linear layers with
nothing between them (one linear map); here they are one.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from crowdfm.errors import ConfigError
from crowdfm.trajectory import DEFAULT_BASIS


@dataclass(frozen=True)
class VQVAEConfig:
    num_coeffs: int = 11
    """control points per axis"""
    channels: int = 96
    """encoder channels = number of latent vectors (the code sequence length)"""
    kernel: int = 11
    """encoder convolution kernel"""
    conv_layers: int = 12
    """encoder convolutions"""
    latent_dim: int = 4
    """dimension of each latent vector"""
    codebook_size: int = 64
    """codebook vectors"""
    beta: float = 0.2
    """commitment weight inside the VQ term"""
    vq_weight: float = 1e-5
    """weight of the VQ term against the position MSE"""
    decoder_width: int = 1024
    """width of the decoder MLP"""
    decoder_layers: int = 4
    """hidden Linear + BatchNorm + ReLU layers of the decoder"""

    def __post_init__(self):
        for name in ("num_coeffs", "channels", "kernel", "conv_layers", "latent_dim", "codebook_size",
                     "decoder_width", "decoder_layers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"VQVAEConfig.{name} must be an integer >= 1, got {v!r}")
        if self.kernel % 2 == 0:
            raise ConfigError(f"VQVAEConfig.kernel must be odd ('same' padding), got {self.kernel}")
        if self.codebook_size < 2:
            raise ConfigError(f"VQVAEConfig.codebook_size must be >= 2, got {self.codebook_size}")
        for name in ("beta", "vq_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"VQVAEConfig.{name} must be a finite number >= 0, got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class VQOutput:
    reconstruction: torch.Tensor
    """(B, 2, n+1) decoded coefficients, starting at the origin"""
    codes: torch.Tensor
    """(B, L) long: the nearest codebook vector of each latent"""
    latents: torch.Tensor
    """(B, L, d) encoder outputs z_e"""
    quantized: torch.Tensor
    """(B, L, d) their codebook vectors e (with gradient to the codebook)"""


def start_at_origin(xi: torch.Tensor) -> torch.Tensor:
    """xi (..., 2, n+1) minus its first control point (c0 = 0)."""
    return xi - xi[..., :1]


class VQVAE(nn.Module):
    def __init__(self, config: VQVAEConfig = VQVAEConfig()):
        super().__init__()
        self.config = cfg = config
        layers, width = [], 2
        for _ in range(cfg.conv_layers):
            layers += [nn.Conv1d(width, cfg.channels, cfg.kernel, padding=cfg.kernel // 2), nn.BatchNorm1d(cfg.channels),
                       nn.ReLU()]
            width = cfg.channels
        self.encoder = nn.Sequential(*layers)
        self.to_latent = nn.Linear(cfg.num_coeffs, cfg.latent_dim)
        self.codebook = nn.Embedding(cfg.codebook_size, cfg.latent_dim)
        layers, width = [], cfg.channels * cfg.latent_dim
        for _ in range(cfg.decoder_layers):
            layers += [nn.Linear(width, cfg.decoder_width), nn.BatchNorm1d(cfg.decoder_width), nn.ReLU()]
            width = cfg.decoder_width
        layers.append(nn.Linear(width, 2 * cfg.num_coeffs))
        self.decoder = nn.Sequential(*layers)

    @property
    def sequence_length(self) -> int:
        """L, codes per trajectory"""
        return self.config.channels

    def encode(self, xi: torch.Tensor) -> torch.Tensor:
        """xi (B, 2, n+1) metres -> latents z_e (B, L, d)."""
        return self.to_latent(self.encoder(start_at_origin(xi)))

    def nearest(self, latents: torch.Tensor) -> torch.Tensor:
        """latents (B, L, d) -> codes (B, L) long, the nearest codebook vector (squared Euclidean distance)."""
        weight = self.codebook.weight  # (C, d)
        d2 = (latents.pow(2).sum(-1, keepdim=True) - 2 * latents @ weight.T + weight.pow(2).sum(-1))  # (B, L, C)
        return d2.argmin(-1)

    def decode_latents(self, quantized: torch.Tensor) -> torch.Tensor:
        """(B, L, d) -> coefficients (B, 2, n+1), starting at the origin."""
        out = self.decoder(quantized.flatten(1)).view(-1, 2, self.config.num_coeffs)
        return start_at_origin(out)

    def decode_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """codes (B, L) long -> coefficients (B, 2, n+1), starting at the origin."""
        return self.decode_latents(self.codebook(codes))

    def forward(self, xi: torch.Tensor) -> VQOutput:
        latents = self.encode(xi)  # (B, L, d)
        codes = self.nearest(latents.detach())
        quantized = self.codebook(codes)  # (B, L, d)
        straight = latents + (quantized - latents).detach()  # forward value e, gradient to z_e
        return VQOutput(self.decode_latents(straight), codes, latents, quantized)


def vq_loss(model: VQVAE, out: VQOutput, xi: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of a batch xi (B, 2, n+1) and its `VQOutput`: (loss, {"position_mse", "vq"})."""
    cfg = model.config
    P = DEFAULT_BASIS.torch_matrices(xi.dtype, xi.device)[0]  # (N, n+1)
    target = start_at_origin(xi) @ P.T  # (B, 2, N) positions
    position_mse = F.mse_loss(out.reconstruction @ P.T, target)
    codebook = F.mse_loss(out.quantized, out.latents.detach())
    commitment = F.mse_loss(out.latents, out.quantized.detach())
    vq = codebook + cfg.beta * commitment
    return position_mse + cfg.vq_weight * vq, {"position_mse": float(position_mse.detach()), "vq": float(vq.detach())}
