"""The whole CrowdSurfer model: VQ-VAE + observation embedding + PixelCNN prior, and its configuration.

    model = CrowdSurferModel(CrowdSurferModelConfig())
    inputs = network_inputs(...)                              # crowdfm.models.crowdsurfer.inputs
    coeffs = model.sample(inputs, 50, generator)              # (B, 50, 2, 11) metres, ego frame, c0 = 0

Trained in two stages (`crowdfm.train.crowdsurfer`): the VQ-VAE on expert trajectories, then, with the VQ-VAE
frozen, the embedding and the prior by cross-entropy to the codes of the expert trajectories.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch
from torch import nn

from crowdfm.errors import ConfigError
from crowdfm.models.crowdsurfer.embedding import EmbeddingConfig, ObservationEmbedding
from crowdfm.models.crowdsurfer.inputs import HistoryConfig, OccupancyConfig
from crowdfm.models.crowdsurfer.pixelcnn import PixelCNNPrior, PriorConfig
from crowdfm.models.crowdsurfer.vqvae import VQVAE, VQVAEConfig

_SECTIONS = {"vqvae": VQVAEConfig, "prior": PriorConfig, "embedding": EmbeddingConfig, "occupancy": OccupancyConfig,
             "history": HistoryConfig}


def _section(cls, value, where: str):
    if isinstance(value, cls):
        return value
    if not isinstance(value, dict):
        raise ConfigError(f"CrowdSurferModelConfig.{where} must be a {cls.__name__} or a dict, got {value!r}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ConfigError(f"CrowdSurferModelConfig.{where} has unknown fields {unknown} (known: {sorted(known)})")
    return cls(**value)


@dataclass(frozen=True)
class CrowdSurferModelConfig:
    vqvae: VQVAEConfig = field(default_factory=VQVAEConfig)
    """the VQ-VAE over the (2, 11) coefficients"""
    prior: PriorConfig = field(default_factory=PriorConfig)
    """the PixelCNN prior over the codes"""
    embedding: EmbeddingConfig = field(default_factory=EmbeddingConfig)
    """the observation embedding (the prior's condition)"""
    occupancy: OccupancyConfig = field(default_factory=OccupancyConfig)
    """the occupancy map the embedding sees"""
    history: HistoryConfig = field(default_factory=HistoryConfig)
    """the pedestrian-history window the embedding sees"""

    def __post_init__(self):
        for name, cls in _SECTIONS.items():
            object.__setattr__(self, name, _section(cls, getattr(self, name), name))

    def to_dict(self) -> dict:
        return {name: getattr(self, name).to_dict() if hasattr(getattr(self, name), "to_dict")
                else {f.name: getattr(getattr(self, name), f.name) for f in fields(cls)} for name, cls in _SECTIONS.items()}

    @classmethod
    def from_dict(cls, d: dict) -> CrowdSurferModelConfig:
        unknown = sorted(set(d) - set(_SECTIONS))
        if unknown:
            raise ConfigError(f"CrowdSurferModelConfig has unknown sections {unknown} (known: {sorted(_SECTIONS)})")
        return cls(**d)


class CrowdSurferModel(nn.Module):
    def __init__(self, config: CrowdSurferModelConfig = CrowdSurferModelConfig()):
        super().__init__()
        self.config = config
        self.vqvae = VQVAE(config.vqvae)
        self.embedding = ObservationEmbedding(config.embedding, config.occupancy.size)
        self.prior = PixelCNNPrior(config.prior, config.vqvae.codebook_size, config.vqvae.channels,
                                   config.embedding.dim)

    def prior_nll(self, inputs: dict[str, torch.Tensor], codes: torch.Tensor) -> torch.Tensor:
        """Mean cross-entropy (nats per code) of codes (B, L) given the observation inputs (B rows)."""
        return self.prior.nll(codes, self.embedding(inputs))

    @torch.no_grad()
    def sample(self, inputs: dict[str, torch.Tensor], num: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """num trajectories per observation: (B, num, 2, n+1) coefficients, metres, ego frame, starting at the
        origin. Runs in eval mode."""
        was_training = self.training
        self.eval()
        try:
            codes = self.prior.sample(self.embedding(inputs), num, generator)  # (B, num, L)
            coeffs = self.vqvae.decode_codes(codes.flatten(0, 1))  # (B * num, 2, n+1)
        finally:
            self.train(was_training)
        return coeffs.view(*codes.shape[:2], *coeffs.shape[1:])
