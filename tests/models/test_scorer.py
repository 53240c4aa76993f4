import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.models.encoders import EncoderConfig
from crowdfm.models.scorer import Scorer, ScorerConfig, closest_candidate, constant_velocity_xi, scorer_loss
from crowdfm.trajectory import DEFAULT_BASIS

SMALL = EncoderConfig(d_model=32, point_hidden=16, fusion_layers=1)


def small_scorer(seed=0, **kw) -> Scorer:
    torch.manual_seed(seed)  # module initialisation draws from torch's default generator
    return Scorer(ScorerConfig(encoder=kw.pop("encoder", SMALL), **{"d_model": 32, "traj_channels": 32, **kw})).eval()


def random_inputs(b: int, g: torch.Generator, n_pts=6, n_peds=4) -> dict[str, torch.Tensor]:
    """A raw model input batch (crowdfm.models.inputs keys)."""
    heading = torch.randn(b, 2, generator=g)
    return dict(
        points=3 * torch.randn(b, n_pts, 2, generator=g), points_mask=torch.rand(b, n_pts, generator=g) < 0.7,
        peds=2 * torch.randn(b, n_peds, 4, generator=g), peds_mask=torch.rand(b, n_peds, generator=g) < 0.6,
        heading=heading / heading.norm(dim=1, keepdim=True), velocity=torch.rand(b, 2, generator=g),
        acceleration=torch.randn(b, 2, generator=g),
    )


def random_candidates(b, k, g):
    return 2 * torch.randn(b, k, 2, 11, generator=g)  # (B, K, 2, 11)


def test_config_validation():
    with pytest.raises(ConfigError, match="divisible by num_heads"):
        ScorerConfig(d_model=60, num_heads=8)
    with pytest.raises(ConfigError, match="num_layers"):
        ScorerConfig(num_layers=0)
    with pytest.raises(ConfigError, match="dropout"):
        ScorerConfig(dropout=1.0)
    cfg = ScorerConfig(encoder={"d_model": 32, "use_velocity_token": False})
    assert isinstance(cfg.encoder, EncoderConfig) and cfg.encoder.num_tokens == 3
    default = ScorerConfig()
    assert (default.num_heads, default.num_layers) == (8, 4)  # the paper's fusion Transformer


@pytest.mark.parametrize("velocity_token", [True, False])
def test_shapes_and_context_token_count(velocity_token):
    g = torch.Generator().manual_seed(1)
    enc = EncoderConfig(d_model=16, fusion_layers=1, use_velocity_token=velocity_token)
    scorer = small_scorer(encoder=enc)  # context width 16 projected to the scorer's 32
    inputs, cand = random_inputs(3, g), random_candidates(3, 5, g)
    tokens = scorer.encode(inputs)
    assert tokens.shape == (3, enc.num_tokens, 32)  # projected to the scorer's width
    logits = scorer(inputs, cand)
    assert logits.shape == (3, 5) and torch.isfinite(logits).all()
    torch.testing.assert_close(logits, scorer.score(cand, tokens))
    wrong = torch.zeros(3, enc.num_tokens + 1, 32)
    with pytest.raises(CrowdFMError, match="context must have shape"):
        scorer.score(cand, wrong)
    with pytest.raises(CrowdFMError, match="candidates must have shape"):
        scorer.score(cand[..., :10], tokens)


@pytest.mark.parametrize("relative", [False, True])
def test_permutation_equivariance(relative):
    g = torch.Generator().manual_seed(2)
    scorer = small_scorer(relative_to_velocity=relative)
    inputs, cand = random_inputs(4, g), random_candidates(4, 9, g)
    with torch.no_grad():
        logits = scorer(inputs, cand)
        for _ in range(3):
            perm = torch.randperm(9, generator=g)
            torch.testing.assert_close(scorer(inputs, cand[:, perm]), logits[:, perm], atol=1e-5, rtol=1e-5)


def test_constant_velocity_coefficients_are_the_line_v_t():
    v = torch.tensor([[1.3, -0.4], [0.0, 0.7]])
    xi = constant_velocity_xi(v, 11, DEFAULT_BASIS.horizon)  # (2, 2, 11)
    paths = DEFAULT_BASIS.positions_torch(xi)  # (2, N, 2)
    t = torch.as_tensor(DEFAULT_BASIS.times, dtype=torch.float32)
    torch.testing.assert_close(paths, v[:, None, :] * t[:, None], atol=1e-5, rtol=1e-5)


def test_relative_to_velocity_sees_the_ego_velocity():
    """With `relative_to_velocity` the candidates' tokens depend on the ego velocity (it enters twice: the
    context's velocity token and the candidates' departure from v t); a missing velocity is an error."""
    g = torch.Generator().manual_seed(4)
    scorer = small_scorer(relative_to_velocity=True)
    assert scorer.trajectory.convs[0].in_channels == 4
    inputs, cand = random_inputs(2, g), random_candidates(2, 5, g)
    with torch.no_grad():
        tokens = scorer.encode(inputs)
        a = scorer.score(cand, tokens, None, inputs["velocity"])
        b = scorer.score(cand, tokens, None, inputs["velocity"] + 0.5)  # same context tokens, other velocity
        torch.testing.assert_close(scorer(inputs, cand), a)
    assert not torch.allclose(a, b)
    with pytest.raises(CrowdFMError, match="velocity must have shape"):
        scorer.score(cand, tokens)


def test_masked_candidates_have_no_influence():
    g = torch.Generator().manual_seed(3)
    scorer = small_scorer()
    inputs, cand = random_inputs(2, g), random_candidates(2, 6, g)
    mask = torch.tensor([[True, False, True, True, False, True], [False, True, True, True, True, True]])
    with torch.no_grad():
        logits = scorer(inputs, cand, mask)
        assert torch.isinf(logits[~mask]).all() and (logits[~mask] < 0).all()
        assert torch.isfinite(logits[mask]).all()
        # anything (even NaN) in a padded slot changes nothing
        other = cand.clone()
        other[~mask] = float("nan")
        torch.testing.assert_close(scorer(inputs, other, mask), logits)
        # and the real candidates score as if the padded ones were not there at all
        for b in range(2):
            alone = scorer({k: v[b : b + 1] for k, v in inputs.items()}, cand[b : b + 1, mask[b]])
            torch.testing.assert_close(alone[0], logits[b, mask[b]], atol=1e-5, rtol=1e-5)
    with pytest.raises(CrowdFMError, match="rows \\[1\\] have no real candidate"):
        scorer(inputs, cand, torch.tensor([[True] * 6, [False] * 6]))
    with pytest.raises(CrowdFMError, match="candidates_mask must have shape"):
        scorer(inputs, cand, mask[:, :5])


def test_candidates_are_normalised_with_the_buffers():
    """Fitting the normaliser changes the scores; the statistics live in the state dict."""
    g = torch.Generator().manual_seed(4)
    scorer = small_scorer()
    inputs, cand = random_inputs(2, g), random_candidates(2, 4, g)
    with torch.no_grad():
        before = scorer(inputs, cand)
        scorer.normalizer.fit(10 * cand.flatten(0, 1), {k: v for k, v in inputs.items()})
        after = scorer(inputs, cand)
    assert not torch.allclose(before, after)
    state = scorer.state_dict()
    assert "normalizer.xi_std" in state and torch.equal(state["normalizer.xi_std"], scorer.normalizer.xi_std)


@given(st.integers(1, 4), st.integers(1, 7), st.integers(2, 9), st.integers(0, 10_000))
@settings(max_examples=30, deadline=None)
def test_label_is_the_loop_argmin(b, k, n, seed):
    g = torch.Generator().manual_seed(seed)
    paths = torch.randn(b, k, n, 2, generator=g, dtype=torch.float64)
    expert = torch.randn(b, n, 2, generator=g, dtype=torch.float64)
    mask = torch.rand(b, k, generator=g) < 0.7
    mask[:, 0] = True
    labels = closest_candidate(paths, expert, mask)
    for i in range(b):
        best, best_d = None, math.inf
        for j in range(k):
            d = sum(math.dist(paths[i, j, t].tolist(), expert[i, t].tolist()) for t in range(n)) / n
            if mask[i, j] and d < best_d:
                best, best_d = j, d
        assert labels[i].item() == best


def test_label_uses_the_mean_distance_not_the_endpoint():
    """Candidate 0 ends at the expert's end but is far on the way; candidate 1 is close all along."""
    t = torch.linspace(0, 1, 5)[:, None]
    expert = torch.cat([t, 0 * t], 1)[None]  # (1, 5, 2) along x
    bend = torch.cat([t, 2 * torch.sin(math.pi * t)], 1)  # ends at (1, 0), bulges to y = 2
    near = torch.cat([t, 0 * t + 0.1], 1)
    assert closest_candidate(torch.stack([bend, near])[None], expert).item() == 1


def test_loss_closed_form():
    logits = torch.tensor([[2.0, 0.0, -1.0]], requires_grad=True)
    paths = torch.tensor([[[[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]], [[0.0, 0.0], [3.0, 0.0]]]])  # (1,3,2,2)
    expert = torch.tensor([[[0.0, 0.0], [0.0, 0.9]]])  # candidate 1 is closest
    cost = torch.tensor([[1.0, 4.0, 0.5]])
    loss = scorer_loss(logits, paths, expert, cost, lam=0.3)
    p = np.exp([2.0, 0.0, -1.0]) / np.exp([2.0, 0.0, -1.0]).sum()
    expected = -math.log(p[1]) + 0.3 * float(p @ [1.0, 4.0, 0.5])
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    loss.backward()
    # d/dlogit_k: CE gives p - onehot(1); the expected cost gives lam * p_k (c_k - E[c])
    grad = p - np.eye(3)[1] + 0.3 * p * (np.array([1.0, 4.0, 0.5]) - p @ [1.0, 4.0, 0.5])
    np.testing.assert_allclose(logits.grad[0].numpy(), grad, rtol=1e-5)


def test_loss_with_masked_candidates():
    """A padded candidate with an infinite cost and -inf logit is ignored; the loss equals the unpadded one."""
    g = torch.Generator().manual_seed(5)
    logits, paths = torch.randn(2, 4, generator=g), torch.randn(2, 4, 6, 2, generator=g)
    expert, cost = torch.randn(2, 6, 2, generator=g), torch.rand(2, 4, generator=g)
    mask = torch.tensor([[True, True, True, False], [True, True, True, False]])
    padded_paths = paths.clone()
    padded_paths[:, 3] = expert  # the padded slot would be the closest if it counted
    padded_cost = cost.clone()
    padded_cost[:, 3] = float("inf")
    padded = scorer_loss(logits.masked_fill(~mask, float("-inf")), padded_paths, expert, padded_cost, 0.5, mask)
    plain = scorer_loss(logits[:, :3], paths[:, :3], expert, cost[:, :3], 0.5)
    assert torch.isfinite(padded)
    torch.testing.assert_close(padded, plain)
    with pytest.raises(CrowdFMError, match="must agree on"):
        scorer_loss(logits, paths, expert, cost[:, :3], 0.5)


def test_soft_loss_closed_form():
    """temperature > 0: cross-entropy to q = softmax(-d / temperature) (d: mean path distance), by hand."""
    logits = torch.tensor([[1.0, 0.5, -1.0]], requires_grad=True)
    paths = torch.tensor([[[[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]], [[0.0, 0.0], [3.0, 0.0]]]])  # (1,3,2,2)
    expert = torch.tensor([[[0.0, 0.0], [0.0, 0.9]]])
    cost = torch.tensor([[1.0, 4.0, 0.5]])
    d = np.array([math.hypot(1.0, 0.9), 0.1, math.hypot(3.0, 0.9)]) / 2  # mean over the 2 times (the first is 0)
    q = np.exp(-d / 0.2) / np.exp(-d / 0.2).sum()
    p = np.exp([1.0, 0.5, -1.0]) / np.exp([1.0, 0.5, -1.0]).sum()
    loss = scorer_loss(logits, paths, expert, cost, lam=0.3, temperature=0.2)
    assert loss.item() == pytest.approx(-(q * np.log(p)).sum() + 0.3 * float(p @ [1.0, 4.0, 0.5]), rel=1e-6)
    loss.backward()
    grad = p - q + 0.3 * p * (np.array([1.0, 4.0, 0.5]) - p @ [1.0, 4.0, 0.5])
    np.testing.assert_allclose(logits.grad[0].numpy(), grad, rtol=1e-5, atol=1e-7)
    with pytest.raises(CrowdFMError, match="temperature"):
        scorer_loss(logits, paths, expert, cost, lam=0.3, temperature=-1.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.05, 2.0))
def test_soft_loss_limits_and_padding(seed, temperature):
    """A vanishing temperature gives the hard label's loss; padded candidates (mask False, logit -inf) are
    ignored; the gradient stays finite."""
    g = torch.Generator().manual_seed(seed)
    logits, paths = torch.randn(3, 5, generator=g), torch.randn(3, 5, 4, 2, generator=g)
    expert, cost = torch.randn(3, 4, 2, generator=g), torch.rand(3, 5, generator=g)
    hard = scorer_loss(logits, paths, expert, cost, 0.2)
    torch.testing.assert_close(scorer_loss(logits, paths, expert, cost, 0.2, temperature=1e-6), hard)
    mask = torch.tensor([True, True, True, True, False]).expand(3, 5)
    padded_paths = paths.clone()
    padded_paths[:, 4] = expert  # the padded slot would be the closest if it counted
    leaf = logits.masked_fill(~mask, float("-inf")).requires_grad_(True)
    padded = scorer_loss(leaf, padded_paths, expert, cost, 0.2, mask, temperature=temperature)
    plain = scorer_loss(logits[:, :4], paths[:, :4], expert, cost[:, :4], 0.2, temperature=temperature)
    torch.testing.assert_close(padded, plain)
    padded.backward()
    assert torch.isfinite(leaf.grad).all()


def test_learns_to_pick_the_closest_candidate():
    """Toy task: the expert walks 5 m along the heading; candidates are straight lines in random directions.
    The scorer must read the goal token to find the closest one (chance = 1/8)."""
    g = torch.Generator().manual_seed(6)
    scorer = small_scorer(num_layers=2, encoder=EncoderConfig(d_model=32, point_hidden=16, fusion_layers=1,
                                                              use_velocity_token=False)).train()
    P = torch.as_tensor(DEFAULT_BASIS.P, dtype=torch.float32)  # (50, 11)
    s = torch.linspace(0, 1, 11)
    b, k = 64, 8

    def batch():
        inputs = random_inputs(b, g, n_pts=4, n_peds=3)
        angles = 2 * math.pi * torch.rand(b, k, generator=g)
        cand = torch.stack([angles.cos(), angles.sin()], -1)[..., None] * 5 * s  # (B, K, 2, 11)
        expert = inputs["heading"][..., None] * 5 * s  # (B, 2, 11)
        return inputs, cand, torch.einsum("nc,bkdc->bknd", P, cand), torch.einsum("nc,bdc->bnd", P, expert)

    opt = torch.optim.Adam(scorer.parameters(), lr=3e-3)
    for _ in range(60):
        inputs, cand, paths, expert = batch()
        loss = scorer_loss(scorer(inputs, cand), paths, expert, torch.zeros(b, k), lam=0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    scorer.eval()
    with torch.no_grad():
        hits = []
        for _ in range(4):
            inputs, cand, paths, expert = batch()
            hits.append(scorer(inputs, cand).argmax(1) == closest_candidate(paths, expert))
    accuracy = torch.cat(hits).float().mean().item()
    print(f"toy accuracy {accuracy:.2f}")
    assert accuracy > 0.6, accuracy
