"""inspect-data: counts, per-world breakdown and statistics against plain loops; the PNGs are written."""

import json

import numpy as np
import pytest
from PIL import Image

from crowdfm.data.inspect import inspect_data, path_lengths, summarize, text_histogram
from crowdfm.data.store import ShardStore, make_schema, stack_samples, synthetic_sample
from crowdfm.errors import ConfigError
from crowdfm.trajectory import DEFAULT_BASIS


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("expert")
    rng = np.random.default_rng(3)
    samples = [synthetic_sample(rng, world=w, seed=s, step=t) for w, s, n in [("a", 1, 5), ("a", 2, 3), ("b", 1, 4)] for t in range(n)]
    store = ShardStore(root, schema=make_schema())
    store.append(stack_samples(samples[:6]))
    store.append(stack_samples(samples[6:]))
    return root, samples


def test_path_length_of_straight_lines_is_speed_times_horizon():
    speeds = np.array([0.0, 0.5, 1.0])
    coeffs = np.stack([DEFAULT_BASIS.straight_line(np.array([1.0, -2.0]), np.array([0.6, 0.8]) * s) for s in speeds])
    np.testing.assert_allclose(path_lengths(coeffs, DEFAULT_BASIS), speeds * DEFAULT_BASIS.horizon, rtol=1e-9, atol=1e-12)


def test_summary_counts_and_statistics_match_a_plain_loop(dataset_dir):
    root, samples = dataset_dir
    summary = inspect_data(str(root), out=str(root / "report"), grid=4)
    assert summary["samples"] == 12 and summary["episodes"] == 3 and summary["shards"] == 2
    assert summary["worlds"] == {"a": {"samples": 8, "episodes": 2}, "b": {"samples": 4, "episodes": 1}}
    for i, s in enumerate(samples):
        assert summary["stats"]["modes"][i] == len(s.coeffs)
        assert summary["stats"]["speed"][i] == pytest.approx(float(np.hypot(*s.observation.velocity)), rel=1e-6)
        pos = DEFAULT_BASIS.positions(s.coeffs[0].astype(np.float64))
        ref = sum(float(np.hypot(*(pos[k + 1] - pos[k]))) for k in range(len(pos) - 1))
        assert summary["stats"]["path_length"][i] == pytest.approx(ref, rel=1e-6)
    assert sum(summary["executors"].values()) == 12
    saved = json.loads((root / "report" / "summary.json").read_text())
    assert saved["samples"] == 12 and saved["stats"]["modes"]["max"] == max(len(s.coeffs) for s in samples)
    for name in ("histograms.png", "samples.png"):
        with Image.open(root / "report" / name) as im:
            assert im.size[0] > 100 and im.size[1] > 100


def test_text_histogram_counts_every_value():
    v = np.random.default_rng(0).normal(size=500)
    lines = text_histogram(v, bins=7)
    assert len(lines) == 7 and sum(int(line.split()[-1]) for line in lines) == 500


def test_empty_dataset_and_bad_grid(tmp_path, capsys):
    ShardStore(tmp_path, schema=make_schema()).save_manifest()
    assert inspect_data(str(tmp_path))["samples"] == 0
    assert "samples 0" in capsys.readouterr().out
    assert summarize({})["episodes"] == 0
    with pytest.raises(ConfigError, match="grid"):
        inspect_data(str(tmp_path), grid=0)
