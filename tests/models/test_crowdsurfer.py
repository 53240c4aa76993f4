"""The CrowdSurfer networks against plain references: the occupancy map against a loop over points, the history
window against its definition, the VQ-VAE's shapes, nearest code and straight-through gradient, the masked
convolutions' and the prior's causality by perturbation, code-by-code sampling against the full pass, checkpoints."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from tiny_configs import TINY_CROWDSURFER

from crowdfm.errors import CheckpointError, ConfigError, DataError
from crowdfm.models.crowdsurfer.checkpoint import load_crowdsurfer, save_crowdsurfer
from crowdfm.models.crowdsurfer.embedding import EmbeddingConfig
from crowdfm.models.crowdsurfer.inputs import (
    POSITION_LIMIT,
    HistoryConfig,
    OccupancyConfig,
    TrackHistory,
    nearest_tracks,
    network_inputs,
    occupancy_map,
)
from crowdfm.models.crowdsurfer.model import CrowdSurferModel, CrowdSurferModelConfig
from crowdfm.models.crowdsurfer.pixelcnn import MaskedConv1d, PixelCNNPrior, PriorConfig
from crowdfm.models.crowdsurfer.vqvae import VQVAE, VQVAEConfig, vq_loss
from crowdfm.train.crowdsurfer import perplexity
from crowdfm.trajectory import DEFAULT_BASIS


def _model(config=TINY_CROWDSURFER, seed=0) -> CrowdSurferModel:
    torch.manual_seed(seed)
    model = CrowdSurferModel(config)
    for module in model.modules():  # non-trivial BatchNorm statistics, so that eval mode is really exercised
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
    return model.eval()


def _inputs(batch: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return network_inputs(rng.normal(size=(batch, 100, 2)) * 2, rng.random((batch, 100)) < 0.7,
                          rng.normal(size=(batch, 5, 10, 4)), rng.random((batch, 5, 10)) < 0.5, rng.normal(size=(batch, 2)))


# ---------------------------------------------------------------------------------------------- inputs
@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(arrays(np.float64, (7, 2), elements=st.floats(-4.0, 4.0)), arrays(np.bool_, (7,)))
def test_occupancy_map_matches_a_loop_over_points(points, mask):
    config = OccupancyConfig()
    got = occupancy_map(torch.as_tensor(points)[None], torch.as_tensor(mask)[None], config)[0, 0].numpy()
    want = np.zeros((config.size, config.size), np.float32)
    for (x, y), real in zip(points, mask):
        col, row = int(np.floor((x + 3.0) / 0.1)), int(np.floor((y + 3.0) / 0.1))
        if real and 0 <= col < 60 and 0 <= row < 60:
            want[row, col] = 1.0
    np.testing.assert_array_equal(got, want)


def test_occupancy_map_layout_and_odd_input():
    pts = torch.tensor([[[0.05, 0.0], [2.95, -2.95], [3.0, 0.0], [np.nan, 1.0], [-3.0, 2.99]]])
    grid = occupancy_map(pts, torch.ones(1, 5, dtype=torch.bool))[0, 0]
    assert grid[30, 30] == 1 and grid[0, 59] == 1 and grid[59, 0] == 1  # x along columns, y along rows
    assert grid.sum() == 3  # x = 3.0 is outside, NaN is left out
    assert occupancy_map(torch.zeros(2, 0, 2), torch.zeros(2, 0, dtype=torch.bool)).shape == (2, 1, 60, 60)
    with pytest.raises(DataError, match="occupancy_map"):
        occupancy_map(torch.zeros(2, 3), torch.zeros(2, dtype=torch.bool))


def test_track_history_window_holds_the_reports_at_the_lags():
    config = HistoryConfig(steps=3, stride=2, num_peds=2)
    history = TrackHistory(config)
    assert config.lags == (4, 2, 0)
    for cycle in range(6):  # report of cycle c: one track at x = c + 1
        history.push(np.array([[cycle + 1.0, 0, 0, 0], [50.0, 0, 0, 0]]), np.array([True, False]))
        peds, mask = history.window()
        for t, lag in enumerate(config.lags):
            present = cycle - lag >= 0
            assert mask[t, 0] == present and not mask[t, 1]
            assert peds[t, 0, 0] == (cycle - lag + 1 if present else 0.0)
    history.reset()
    assert not history.window()[1].any()


def test_nearest_tracks_drops_padded_and_nonfinite_and_sorts():
    peds = np.array([[3.0, 0, 0, 0], [1.0, 0, 0, 0], [np.nan, 0, 0, 0], [0.5, 0, 0, 0], [2.0, 0, np.inf, 0]])
    out, mask = nearest_tracks(peds, np.array([True, True, True, False, True]), 3)
    np.testing.assert_array_equal(out[:, 0], [1.0, 3.0, 0.0])
    np.testing.assert_array_equal(mask, [True, True, False])


def test_network_inputs_clip_mask_and_fix_the_heading():
    peds = np.zeros((1, 5, 10, 4))
    peds[0, -1, 0] = [1e6, -1e6, 1e6, np.nan]
    mask = np.zeros((1, 5, 10), bool)
    mask[0, -1, :2] = True
    out = network_inputs(np.zeros((1, 100, 2)), np.zeros((1, 100), bool), peds, mask, np.zeros((1, 2)))
    assert not out["peds_mask"][0, -1, 0] and out["peds_mask"][0, -1, 1]  # the NaN track is masked
    assert torch.equal(out["heading"], torch.tensor([[1.0, 0.0]]))
    peds[0, -1, 0, 3] = 0.0
    out = network_inputs(np.zeros((1, 100, 2)), np.zeros((1, 100), bool), peds, mask, np.array([[0.0, 5.0]]))
    assert out["peds"][0, -1, 0].tolist() == [POSITION_LIMIT, -POSITION_LIMIT, POSITION_LIMIT / 4, 0.0]
    assert torch.allclose(out["heading"], torch.tensor([[0.0, 1.0]]))
    with pytest.raises(DataError, match="peds"):
        network_inputs(np.zeros((1, 100, 2)), np.zeros((1, 100), bool), peds[0], mask[0], np.zeros((1, 2)))


# ---------------------------------------------------------------------------------------------- VQ-VAE
def test_vqvae_shapes_origin_and_nearest_code():
    torch.manual_seed(0)
    vq = VQVAE(TINY_CROWDSURFER.vqvae).eval()
    xi = torch.randn(5, 2, 11)
    out = vq(xi)
    assert out.reconstruction.shape == (5, 2, 11) and out.codes.shape == (5, 12) and out.latents.shape == (5, 12, 2)
    assert torch.all(out.reconstruction[..., 0] == 0)  # starts at the robot
    brute = torch.cdist(out.latents.reshape(-1, 2), vq.codebook.weight).argmin(-1).view(5, 12)
    assert torch.equal(out.codes, brute)
    assert torch.allclose(vq.encode(xi), vq.encode(xi + 3.0))  # c0 is subtracted: only the shape matters
    assert torch.allclose(vq.decode_codes(out.codes), out.reconstruction)


def test_default_vqvae_sizes_are_the_issue_ones():
    vq, cfg = VQVAE(), VQVAEConfig()
    convs = [m for m in vq.encoder if isinstance(m, torch.nn.Conv1d)]
    assert len(convs) == 12 and all(c.out_channels == 96 and c.kernel_size == (11,) for c in convs)
    assert vq.codebook.weight.shape == (64, 4) and cfg.beta == 0.2 and cfg.vq_weight == 1e-5
    linears = [m for m in vq.decoder if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(384, 1024)] + [(1024, 1024)] * 3 + [(1024, 22)]


def test_straight_through_gradient_and_codebook_gradient():
    torch.manual_seed(1)
    vq = VQVAE(VQVAEConfig(**{**TINY_CROWDSURFER.vqvae.to_dict(), "vq_weight": 0.0})).train()
    xi = torch.randn(6, 2, 11)
    latents = vq.encode(xi)
    latents.retain_grad()
    codes = vq.nearest(latents.detach())
    quantized = vq.codebook(codes)
    straight = latents + (quantized - latents).detach()
    torch.testing.assert_close(straight, quantized)  # the forward value is the codebook vector (to rounding)
    P = torch.as_tensor(DEFAULT_BASIS.P, dtype=torch.float32)
    loss = (vq.decode_latents(straight) @ P.T).pow(2).mean()
    loss.backward()
    # the decoder's gradient at e is passed to z_e unchanged
    q = quantized.detach().requires_grad_(True)
    (vq.decode_latents(q) @ P.T).pow(2).mean().backward()
    torch.testing.assert_close(latents.grad, q.grad)
    # without the VQ term the codebook gets nothing; with it, its vectors are pulled to the latents
    vq.zero_grad()
    out = vq(xi)
    vq_loss(vq, out, xi)[0].backward()
    assert vq.codebook.weight.grad is None or not vq.codebook.weight.grad.any()
    vq_on = VQVAE(TINY_CROWDSURFER.vqvae).train()
    out = vq_on(xi)
    vq_loss(vq_on, out, xi)[0].backward()
    used = torch.unique(out.codes)
    assert vq_on.codebook.weight.grad[used].abs().sum(-1).gt(0).all()


def test_vq_loss_is_the_position_mse_plus_the_weighted_vq_term():
    torch.manual_seed(2)
    vq = VQVAE(TINY_CROWDSURFER.vqvae)
    xi = torch.randn(4, 2, 11)
    out = vq(xi)
    loss, parts = vq_loss(vq, out, xi)
    pos = lambda c: np.einsum("kn,bdn->bdk", DEFAULT_BASIS.P, c.detach().double().numpy())
    mse = np.mean((pos(out.reconstruction) - pos(xi - xi[..., :1])) ** 2)
    z, e = out.latents.detach().double().numpy(), out.quantized.detach().double().numpy()
    vq_term = np.mean((e - z) ** 2) * (1 + 0.2)
    assert parts["position_mse"] == pytest.approx(mse, rel=1e-5)
    assert float(loss.detach()) == pytest.approx(mse + 1e-5 * vq_term, rel=1e-5)


def test_perplexity_counts_codes_in_use():
    assert perplexity(torch.arange(8).repeat(3), 8) == pytest.approx(8.0)
    assert perplexity(torch.full((10,), 3), 8) == pytest.approx(1.0)
    assert perplexity(torch.tensor([0, 0, 1, 1]), 64) == pytest.approx(2.0)


# ---------------------------------------------------------------------------------------------- PixelCNN
@pytest.mark.parametrize("mask_type", ["A", "B"])
@pytest.mark.parametrize("kernel", [3, 5])
def test_masked_conv_output_i_never_sees_inputs_at_or_after_i(mask_type, kernel):
    torch.manual_seed(3)
    conv = MaskedConv1d(mask_type, 3, 4, kernel, bias=True)
    x = torch.randn(1, 3, 9)
    base = conv(x)
    for j in range(9):
        bumped = x.clone()
        bumped[..., j] += 5.0
        changed = (conv(bumped) - base).abs().amax(1)[0] > 1e-6  # (9,)
        for i in range(9):
            sees = i - kernel // 2 <= j < i or (mask_type == "B" and j == i)
            assert bool(changed[i]) == sees, (i, j)


@pytest.mark.parametrize("positional", [True, False])
def test_prior_logit_i_depends_on_codes_before_i_only(positional):
    config = PriorConfig(channels=8, layers=3, positional=positional)
    torch.manual_seed(4)
    prior = PixelCNNPrior(config, codebook_size=8, length=12, condition_dim=6).eval()
    cond = torch.randn(1, 6)
    codes = torch.randint(0, 8, (1, 12))
    base = prior(codes, cond)
    reach = config.layers * (config.kernel // 2)
    for j in range(12):
        other = codes.clone()
        other[0, j] = (codes[0, j] + 1) % 8
        changed = (prior(other, cond) - base).abs().amax(-1)[0] > 1e-6  # (12,)
        assert not changed[: j + 1].any(), f"code {j} changed a logit at or before it"
        if j + 1 < 12:
            assert changed[j + 1], f"code {j} does not reach logit {j + 1}"
        assert not changed[j + 1 + reach:].any(), "beyond the receptive field"


@pytest.mark.parametrize("kernel", [3, 5])
def test_code_by_code_sampling_draws_from_the_full_pass_logits(kernel):
    """The incremental sampler's logits at every position equal the teacher-forced full pass on the codes it
    drew: code i was drawn given exactly codes < i."""
    config = PriorConfig(channels=8, layers=3, kernel=kernel)
    torch.manual_seed(5)
    prior = PixelCNNPrior(config, codebook_size=8, length=12, condition_dim=6)
    for layer in prior.layers:
        layer.norm.running_mean.uniform_(-0.5, 0.5)
        layer.norm.running_var.uniform_(0.5, 2.0)
    prior.position.data.normal_()
    cond = torch.randn(2, 6)
    codes, logits = prior.sample(cond, 3, torch.Generator().manual_seed(0), return_logits=True)
    assert codes.shape == (2, 3, 12) and logits.shape == (2, 3, 12, 8)
    prior.eval()
    full = prior(codes.flatten(0, 1), cond.repeat_interleave(3, 0)).view(2, 3, 12, 8)
    torch.testing.assert_close(logits, full, atol=1e-5, rtol=1e-5)
    again = prior.sample(cond, 3, torch.Generator().manual_seed(0))
    assert torch.equal(again, codes)  # seeded


def test_sampling_follows_the_logits():
    """A prior that puts (almost) all mass on code (i mod 8) at position i, through the position term: the sampler
    draws exactly that sequence, autoregressive or factorised."""
    for autoregressive in (True, False):
        prior = PixelCNNPrior(PriorConfig(channels=8, layers=2, autoregressive=autoregressive), 8, 12, 4).eval()
        with torch.no_grad():
            for p in prior.parameters():
                p.zero_()
            for layer in prior.layers:
                layer.norm.weight.fill_(1.0)
            prior.position[:8] = 20.0  # tanh half saturated at +1 ...
            prior.position[8:] = -20.0  # ... and the sigmoid half closed: h = 0 except where opened below
            for i in range(12):
                prior.position[8 + i % 8, i] = 20.0  # open channel i mod 8 at position i
            prior.out.weight[:, :, 0] = torch.eye(8) * 50.0
        codes = prior.sample(torch.zeros(1, 4), 5, torch.Generator().manual_seed(1))
        assert torch.equal(codes[0], (torch.arange(12) % 8).expand(5, 12)), autoregressive


def test_factorised_prior_ignores_the_codes():
    prior = PixelCNNPrior(PriorConfig(channels=8, layers=3, autoregressive=False), 8, 12, 6).eval()
    cond = torch.randn(2, 6)
    a = prior(torch.zeros(2, 12, dtype=torch.long), cond)
    b = prior(torch.randint(0, 8, (2, 12)), cond)
    assert torch.equal(a, b)


def test_prior_config_errors():
    with pytest.raises(ConfigError, match="kernel"):
        PriorConfig(kernel=4)
    with pytest.raises(ConfigError, match="autoregressive"):
        PriorConfig(autoregressive="yes")
    with pytest.raises(ConfigError, match="layers"):
        PriorConfig(layers=0)
    with pytest.raises(ConfigError, match="map_channels"):
        EmbeddingConfig(map_channels=())
    with pytest.raises(ConfigError, match="unknown fields"):
        CrowdSurferModelConfig.from_dict({"vqvae": {"width": 3}})


# ---------------------------------------------------------------------------------------------- the model
def test_model_sample_shapes_and_seed():
    model = _model()
    inputs = _inputs(2)
    a = model.sample(inputs, 4, torch.Generator().manual_seed(0))
    b = model.sample(inputs, 4, torch.Generator().manual_seed(0))
    assert a.shape == (2, 4, 2, 11) and torch.equal(a, b) and torch.isfinite(a).all()
    assert torch.all(a[..., 0] == 0)
    assert model.embedding(inputs).shape == (2, 8)
    assert model.prior_nll(inputs, torch.randint(0, 8, (2, 12))).ndim == 0


def test_default_model_shapes():
    model = CrowdSurferModel().eval()
    assert model.embedding(_inputs(1)).shape == (1, 32)
    assert len(model.prior.layers) == 11 and model.prior.config.channels == 32
    assert model.prior.length == 96 and model.prior.codebook_size == 64


def test_checkpoint_round_trip_and_stage_check(tmp_path):
    model = _model()
    save_crowdsurfer(model, tmp_path / "a", {"stages": ["vqvae", "prior"]})
    loaded = load_crowdsurfer(tmp_path / "a", expected=TINY_CROWDSURFER)
    for name, value in model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[name]), name
    inputs = _inputs(1)
    assert torch.equal(model.sample(inputs, 3, torch.Generator().manual_seed(2)),
                       loaded.sample(inputs, 3, torch.Generator().manual_seed(2)))
    save_crowdsurfer(model, tmp_path / "b", {"stages": ["vqvae"]})
    with pytest.raises(CheckpointError, match="prior stage is not trained"):
        load_crowdsurfer(tmp_path / "b")
    assert load_crowdsurfer(tmp_path / "b", need=("vqvae",)) is not None
    with pytest.raises(CheckpointError, match="prior"):
        load_crowdsurfer(tmp_path / "a", expected=CrowdSurferModelConfig(vqvae=TINY_CROWDSURFER.vqvae,
                                                                           embedding=TINY_CROWDSURFER.embedding))
