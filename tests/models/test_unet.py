"""The vector-field U-Net: exact output shape for 11 control points, conditioning, config validation."""

import math

import pytest
import torch

from crowdfm.errors import ConfigError
from crowdfm.models.unet import ConditionalUNet1D, SinusoidalPosEmb, UNetConfig


@pytest.mark.parametrize("channels", [(16,), (16, 32), (16, 32, 32), (8, 16, 16, 16)])
@pytest.mark.parametrize("length", [11, 12, 7])
def test_returns_exactly_the_input_shape(channels, length):
    net = ConditionalUNet1D(UNetConfig(channels=channels, groups=8, time_dim=8), context_dim=12)
    xi = torch.randn(5, 2, length)
    out = net(xi, torch.rand(5), torch.randn(5, 12))
    assert out.shape == (5, 2, length)


def test_k_draws_share_their_context_row():
    """Row b*K + k of xi is conditioned on context row b: equal to running that row alone."""
    torch.manual_seed(0)
    net = ConditionalUNet1D(UNetConfig(channels=(16, 32), time_dim=8, cross_attention=True), context_dim=16).eval()
    pooled, tokens, tau = torch.randn(2, 16), torch.randn(2, 3, 16), torch.tensor([0.2, 0.7])
    xi = torch.randn(6, 2, 11)  # K = 3 draws for each of 2 contexts
    with torch.no_grad():
        together = net(xi, tau, pooled, tokens)
        for b in range(2):
            for k in range(3):
                alone = net(xi[b * 3 + k : b * 3 + k + 1], tau[b : b + 1], pooled[b : b + 1], tokens[b : b + 1])
                torch.testing.assert_close(together[b * 3 + k : b * 3 + k + 1], alone, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("cross_attention", [False, True])
def test_output_depends_on_tau_context_and_tokens(cross_attention):
    torch.manual_seed(1)
    net = ConditionalUNet1D(UNetConfig(channels=(16, 32), time_dim=8, cross_attention=cross_attention), context_dim=16)
    xi, pooled, tokens = torch.randn(1, 2, 11), torch.randn(1, 16), torch.randn(1, 3, 16)
    base = net(xi, 0.3, pooled, tokens)
    assert not torch.allclose(base, net(xi, 0.8, pooled, tokens))
    assert not torch.allclose(base, net(xi, 0.3, pooled + 1, tokens))
    assert torch.allclose(base, net(xi, 0.3, pooled, tokens + 1)) != cross_attention


def test_scalar_tau_equals_broadcast_tau():
    net = ConditionalUNet1D(UNetConfig(channels=(16,), time_dim=8), context_dim=4)
    xi, pooled = torch.randn(3, 2, 11), torch.randn(3, 4)
    torch.testing.assert_close(net(xi, 0.4, pooled), net(xi, torch.full((3,), 0.4), pooled))


def test_sinusoidal_embedding_closed_form():
    emb = SinusoidalPosEmb(8)(torch.tensor([0.0, 0.5]))
    freqs = [10000 ** (-i / 3) for i in range(4)]
    want = [math.sin(1000 * 0.5 * f) for f in freqs] + [math.cos(1000 * 0.5 * f) for f in freqs]
    torch.testing.assert_close(emb[1], torch.tensor(want), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(emb[0], torch.tensor([0.0] * 4 + [1.0] * 4))


def test_batch_mismatch_and_config_errors():
    net = ConditionalUNet1D(UNetConfig(channels=(16,), time_dim=8), context_dim=4)
    with pytest.raises(ConfigError, match="xi batch 5 is not a multiple of the context batch 2"):
        net(torch.randn(5, 2, 11), 0.1, torch.randn(2, 4))
    with pytest.raises(ConfigError, match="groups=8 must divide every channel count, not \\[12\\]"):
        UNetConfig(channels=(16, 12))
    with pytest.raises(ConfigError, match="kernel_size"):
        UNetConfig(kernel_size=4)
    with pytest.raises(ConfigError, match="channels"):
        UNetConfig(channels=())
