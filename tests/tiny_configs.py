"""The tiny model configurations the tests share (fast on a CPU, the shapes of the real ones).

Importable from any test as `from tiny_configs import ...` (pyproject's pytest `pythonpath` holds tests/)."""

from crowdfm.models.crowdsurfer.embedding import EmbeddingConfig
from crowdfm.models.crowdsurfer.model import CrowdSurferModelConfig
from crowdfm.models.crowdsurfer.pixelcnn import PriorConfig
from crowdfm.models.crowdsurfer.vqvae import VQVAEConfig
from crowdfm.models.encoders import EncoderConfig
from crowdfm.models.flow import FlowModelConfig
from crowdfm.models.scorer import ScorerConfig
from crowdfm.models.unet import UNetConfig

TINY_ENCODER = EncoderConfig(d_model=16, point_hidden=16, fusion_layers=1)
"""a context encoder of width 16 with one fusion layer"""
SMALL_ENCODER = EncoderConfig(d_model=32, point_hidden=16, fusion_layers=1)
"""a context encoder of width 32 (encoder and scorer unit tests)"""
TINY_FLOW = FlowModelConfig(encoder=TINY_ENCODER, unet=UNetConfig(channels=(16, 32), time_dim=8))
"""a flow model with a two-level U-Net"""
TINY_FLOW_ONE_LEVEL = FlowModelConfig(encoder=TINY_ENCODER, unet=UNetConfig(channels=(16,), time_dim=8))
"""a flow model with a one-level U-Net (the scorer tests' flow)"""
TINY_SCORER = ScorerConfig(encoder=TINY_ENCODER, d_model=16, traj_channels=16, num_heads=4, num_layers=1)
"""a scorer of width 16 with one layer"""

TINY_CROWDSURFER = CrowdSurferModelConfig(
    vqvae=VQVAEConfig(channels=12, conv_layers=2, kernel=3, latent_dim=2, codebook_size=8, decoder_width=32,
                      decoder_layers=2),
    prior=PriorConfig(channels=8, layers=3),
    embedding=EmbeddingConfig(dim=8, map_channels=(4, 4), map_hidden=8, ped_hidden=8, lstm_hidden=8))
"""a CrowdSurfer model with the real one's layout: 12 codes of a codebook of 8, a 3-layer prior"""
