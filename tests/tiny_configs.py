"""The tiny model configurations the tests share (fast on a CPU, the shapes of the real ones).

Importable from any test as `from tiny_configs import ...` (pyproject's pytest `pythonpath` holds tests/)."""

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
