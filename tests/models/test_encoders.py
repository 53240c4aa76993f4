"""Model inputs, normaliser and the context encoder: shapes, masks, permutation invariance, no NaN."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError, DataError
from crowdfm.models.encoders import ContextEncoder, EncoderConfig, masked_max
from crowdfm.models.inputs import inputs_from_dict, observation_batch
from crowdfm.models.normalizer import Normalizer
from crowdfm.observation import Observation

SMALL = EncoderConfig(d_model=32, point_hidden=16, fusion_layers=1)


def random_observation(rng: np.random.Generator, n_points: int, n_peds: int) -> Observation:
    obs = Observation.empty(goal=rng.normal(size=2) * 4 + 0.1, velocity=(0.5, 0.0))
    obs.points[:n_points] = rng.normal(size=(n_points, 2)) * 3
    obs.points_mask[:n_points] = True
    obs.peds[:n_peds] = rng.normal(size=(n_peds, 4))
    obs.peds_mask[:n_peds] = True
    return obs


def test_observation_batch_shapes_and_padding():
    rng = np.random.default_rng(0)
    obs = random_observation(rng, 5, 2)
    obs.points[7] = np.nan  # a padded slot: must not leak
    batch = observation_batch([obs, random_observation(rng, 0, 0)])
    assert batch["points"].shape == (2, 100, 2) and batch["points_mask"].shape == (2, 100)
    assert batch["peds"].shape == (2, 10, 4) and batch["peds_mask"].dtype == torch.bool
    for key in ("heading", "velocity", "acceleration"):
        assert batch[key].shape == (2, 2)
    assert torch.isfinite(batch["points"]).all() and batch["points"][0, 7].eq(0).all()
    np.testing.assert_allclose(batch["peds"][0, :2].numpy(), obs.peds[:2])


def test_inputs_from_dict_errors_name_the_field():
    batch = {k: np.asarray(v)[None] for k, v in Observation.empty().as_dict().items()}
    with pytest.raises(DataError, match="peds must have shape"):
        inputs_from_dict({**batch, "peds": np.zeros((1, 10, 3))})
    with pytest.raises(DataError, match="missing.*velocity"):
        inputs_from_dict({k: v for k, v in batch.items() if k != "velocity"})
    bad = {**batch, "heading": np.array([[np.nan, 1.0]])}
    with pytest.raises(DataError, match="heading holds non-finite"):
        inputs_from_dict(bad)
    with pytest.raises(DataError, match="empty"):
        observation_batch([])


def test_normalizer_matches_numpy_statistics_over_real_entries():
    rng = np.random.default_rng(1)
    obs = [random_observation(rng, int(rng.integers(0, 30)), int(rng.integers(0, 10))) for _ in range(20)]
    inputs = observation_batch(obs)
    xi = torch.as_tensor(rng.normal(size=(50, 2, 11)) * 2 + 1, dtype=torch.float32)
    xi[:, :, 0] = 0.0  # the first control point is always the origin
    norm = Normalizer().fit(xi, inputs)
    pts = np.concatenate([o.points[o.points_mask] for o in obs])
    np.testing.assert_allclose(norm.points_mean.numpy(), pts.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.points_std.numpy(), pts.std(0), rtol=1e-4)
    np.testing.assert_allclose(norm.xi_std[:, 0].numpy(), 1e-3)  # floored, not zero
    z = norm.normalize_xi(xi)
    assert torch.isfinite(z).all()
    np.testing.assert_allclose(z[:, :, 1:].mean(0).numpy(), 0, atol=1e-5)
    torch.testing.assert_close(norm.denormalize_xi(z), xi)
    normed = norm.normalize_inputs(inputs)
    assert normed["points"][~inputs["points_mask"]].eq(0).all()
    assert "xi_mean" in norm.state_dict() and "peds_std" in norm.state_dict()


@pytest.mark.parametrize("velocity_token", [True, False])
def test_context_encoder_shapes(velocity_token):
    cfg = EncoderConfig(d_model=32, point_hidden=16, fusion_layers=1, use_velocity_token=velocity_token)
    enc = ContextEncoder(cfg)
    batch = observation_batch([random_observation(np.random.default_rng(i), 10, 3) for i in range(3)])
    tokens, pooled = enc(batch)
    assert tokens.shape == (3, 4 if velocity_token else 3, 32) and pooled.shape == (3, 32)
    torch.testing.assert_close(pooled, tokens.mean(1))


def test_empty_sets_give_finite_outputs_and_gradients():
    """Rows without points or pedestrians are finite, and the learned empty tokens get a real gradient.

    The loss is a fixed random projection of the outputs: `pooled.sum()` would not do, since the pooled output ends
    in a LayerNorm whose features sum to a constant, so its gradient is exactly zero in exact arithmetic. The
    gradient reaching each empty token is checked against a central finite difference in float64."""
    torch.manual_seed(0)
    enc = ContextEncoder(SMALL).double()
    batch = observation_batch([random_observation(np.random.default_rng(0), 0, 0), random_observation(np.random.default_rng(1), 4, 2)])
    batch = {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}
    tokens, pooled = enc(batch)
    assert torch.isfinite(tokens).all() and torch.isfinite(pooled).all()
    gen = torch.Generator().manual_seed(1)
    w_tokens = torch.randn(tokens.shape, generator=gen, dtype=torch.float64)
    w_pooled = torch.randn(pooled.shape, generator=gen, dtype=torch.float64)

    def loss() -> torch.Tensor:
        t, p = enc(batch)
        return (t * w_tokens).sum() + (p * w_pooled).sum()

    loss().backward()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)
    for empty in (enc.static.empty, enc.dynamic.empty):  # the empty tokens are learned
        grad = empty.grad.clone()
        direction = torch.randn(empty.shape, generator=gen, dtype=torch.float64)
        h = 1e-5
        with torch.no_grad():
            empty += h * direction
            up = loss()
            empty -= 2 * h * direction
            down = loss()
            empty += h * direction
        numeric = float(up - down) / (2 * h)
        assert abs(numeric) > 1e-3  # the loss really depends on the empty token
        assert float(grad @ direction) == pytest.approx(numeric, rel=1e-4)
    enc.eval()  # the inference fast path must agree
    with torch.no_grad():
        assert torch.isfinite(enc(batch)[0]).all()


def zero_size(obs: Observation, points: bool, peds: bool) -> Observation:
    """`obs` with its point set and/or pedestrian set replaced by one with zero slots."""
    d = obs.as_dict()
    if points:
        d.update(points=np.zeros((0, 2)), points_mask=np.zeros(0, bool))
    if peds:
        d.update(peds=np.zeros((0, 4)), peds_mask=np.zeros(0, bool))
    return Observation.from_dict(d)


@pytest.mark.parametrize("points, peds", [(True, False), (False, True), (True, True)])
def test_zero_size_sets_encode_exactly_like_fully_masked_ones(points, peds):
    """N = 0 points or M = 0 pedestrians: the same context, bit for bit, as the same scene with every slot masked."""
    torch.manual_seed(0)
    enc = ContextEncoder(SMALL).eval()
    rng = np.random.default_rng(3)
    masked = random_observation(rng, 0 if points else 6, 0 if peds else 3)
    pad = ~masked.points_mask
    masked.points[pad] = rng.normal(size=(int(pad.sum()), 2)) * 9  # junk in the padded slots changes nothing either
    empty = zero_size(masked, points, peds)
    with torch.no_grad():
        a_tokens, a_pooled = enc(observation_batch([masked]))
        b_tokens, b_pooled = enc(observation_batch([empty]))
    assert torch.equal(a_tokens, b_tokens) and torch.equal(a_pooled, b_pooled)
    # and with autograd: the empty tokens still get a gradient through the zero-size set
    enc.train()
    tokens, _ = enc(observation_batch([empty]))
    (tokens * torch.randn(tokens.shape, generator=torch.Generator().manual_seed(0))).sum().backward()
    for used, empty_token in ((points, enc.static.empty), (peds, enc.dynamic.empty)):
        if used:
            assert empty_token.grad is not None and empty_token.grad.abs().max() > 1e-4


def test_masked_max_of_zero_slots_is_empty():
    empty = torch.tensor([7.0, 8.0, 9.0])
    out = masked_max(torch.zeros(2, 0, 3), torch.zeros(2, 0, dtype=torch.bool), empty)
    assert out.shape == (2, 3) and torch.equal(out, empty.expand(2, 3))


def test_masked_max_matches_loop():
    rng = np.random.default_rng(2)
    feats = torch.as_tensor(rng.normal(size=(4, 6, 3)), dtype=torch.float32)
    mask = torch.as_tensor(rng.random((4, 6)) < 0.5)
    mask[0] = False
    empty = torch.tensor([7.0, 8.0, 9.0])
    out = masked_max(feats, mask, empty)
    for b in range(4):
        want = feats[b][mask[b]].max(0).values if mask[b].any() else empty
        torch.testing.assert_close(out[b], want)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 12), st.integers(0, 10), st.randoms(use_true_random=False))
def test_encoder_ignores_padding_and_point_order(n_points, n_peds, rnd):
    """Permuting the real points, or changing padded slots, leaves the context unchanged."""
    torch.manual_seed(0)
    enc = ContextEncoder(SMALL).eval()
    rng = np.random.default_rng(rnd.randint(0, 2**31))
    obs = random_observation(rng, n_points, n_peds)
    shuffled = Observation.from_dict(obs.as_dict())
    shuffled.points[:n_points] = obs.points[rng.permutation(n_points)]
    shuffled.points[n_points:] = rng.normal(size=(100 - n_points, 2)) * 50  # junk in padded slots
    shuffled.peds[n_peds:] = rng.normal(size=(10 - n_peds, 4)) * 50
    with torch.no_grad():
        a = enc(observation_batch([obs]))[1]
        b = enc(observation_batch([shuffled]))[1]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_encoder_config_validation():
    with pytest.raises(ConfigError, match="d_model=30 must be divisible by fusion_heads=8"):
        EncoderConfig(d_model=30, ped_heads=1)
    with pytest.raises(ConfigError, match="fusion_layers"):
        EncoderConfig(fusion_layers=0)
    with pytest.raises(ConfigError, match="max_peds=4"):
        ContextEncoder(EncoderConfig(d_model=32, max_peds=4))(observation_batch([Observation.empty()]))
