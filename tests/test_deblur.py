"""Learned deblurring (issue 3): dataset, generator, training step, restore hook, shipped model."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from shakecam.deblur.dataset import (FAMILIES, FAMILY_NAMES, DatasetParams, content_hash, load_split, make_dataset,
                                     render_sample)
from shakecam.deblur.model import (ContentLoss, GeneratorConfig, GeneratorConfigV1, GhostDeblurGenerator,
                                   GhostDeblurGeneratorV1, HalfInstanceNorm)
from shakecam.deblur.train import detect_crop, load_deblur_fn, load_generator, save_generator, train, train_step
from synth_blur import render_blurred

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "deblur" / "ghost-v2.pt"
V1 = REPO / "models" / "deblur" / "ghost-v1.pt"


@pytest.fixture(scope="module")
def tiny_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    kw = dict(n_train=24, n_val=6, n_test=10, crop_px=64, shard_size=12)
    a = make_dataset("a", out_root=root, seed=3, **kw)
    b = make_dataset("b", out_root=root, seed=3, **kw)
    c = make_dataset("c", out_root=root, seed=4, **kw)
    return a, b, c


def test_dataset_deterministic_and_hashed(tiny_sets):
    a, b, c = tiny_sets
    ma, mb, mc = (json.loads((d / "manifest.json").read_text()) for d in (a, b, c))
    assert ma["counts"] == {"train": 24, "val": 6, "test": 10}
    assert ma["shards"] == mb["shards"] and ma["content_hash"] == mb["content_hash"]
    assert mc["content_hash"] != ma["content_hash"]
    # the manifest's hashes are those of the files
    for name, h in ma["shards"].items():
        assert hashlib.sha256((a / name).read_bytes()).hexdigest() == h
    assert content_hash(ma["shards"]) == ma["content_hash"]
    assert sorted(ma["shards"]) == ["test-000.npz", "train-000.npz", "train-001.npz", "val-000.npz"]
    tr = load_split(a, "train")
    assert tr["blurry"].shape == (24, 64, 64) and tr["blurry"].dtype == np.uint8
    assert tr["sharp"].shape == (24, 64, 64) and tr["corners"].shape == (24, 4, 2)


def test_dataset_sharp_targets_decode_with_their_id(tiny_sets):
    """The target is a real tag of its family and id at the stored mid-exposure corners."""
    a = tiny_sets[0]
    d = {k: np.concatenate([load_split(a, s)[k] for s in ("train", "val", "test")]) for k in ("sharp", "family", "tag_id", "corners")}
    n = ok = 0
    for i in range(len(d["sharp"])):
        f = int(d["family"][i])
        if f < 0 or FAMILIES[FAMILY_NAMES[f]][1] is None:
            continue
        n += 1
        obs = detect_crop(d["sharp"][i], FAMILIES[FAMILY_NAMES[f]][1])
        hit = [c for tid, c in obs if tid == d["tag_id"][i]]
        assert all(tid == d["tag_id"][i] for tid, _ in obs)
        if hit:
            ok += 1
            assert np.linalg.norm(hit[0].mean(axis=0) - d["corners"][i].mean(axis=0)) < 1.0
    assert n >= 15 and ok >= 0.9 * n


def test_half_instance_norm_is_instance_norm_on_half():
    torch.manual_seed(0)
    m = HalfInstanceNorm(8)
    with torch.no_grad():
        m.norm.weight.uniform_(0.5, 2)
        m.norm.bias.uniform_(-1, 1)
    x = torch.randn(3, 8, 12, 10) * 3 + 1
    ref = torch.cat([torch.nn.functional.instance_norm(x[:, :4], weight=m.norm.weight, bias=m.norm.bias), x[:, 4:]], 1)
    assert torch.allclose(m(x), ref, atol=1e-5)
    assert torch.allclose(m(x.to(memory_format=torch.channels_last)), ref, atol=1e-5)


def test_generator_shape_range_identity_and_clamp():
    g = GhostDeblurGenerator(GeneratorConfig()).eval()
    assert g.stride == 8
    x = torch.rand(2, 1, 48, 80) * 2 - 1
    with torch.no_grad():
        y = g(x)
    assert y.shape == x.shape
    assert torch.allclose(y, x, atol=1e-6)  # zero-initialised last conv: identity at init
    with torch.no_grad():
        g.out.bias.fill_(5.0)
        y = g(x)
    assert float(y.max()) <= 1.0 and float(y.min()) >= -1.0
    assert torch.allclose(y, torch.clamp(torch.tanh(torch.tensor(5.0)) + x, -1, 1), atol=1e-5)
    assert 0.3 < float((y == 1.0).float().mean()) < 0.7  # clamped wherever x > 1 - tanh(5)
    # no convolution at full resolution, no transposed convolution
    convs = [m for m in g.modules() if isinstance(m, torch.nn.modules.conv._ConvNd)]
    assert convs and not any(isinstance(m, torch.nn.ConvTranspose2d) for m in convs)
    assert g.stem[0].in_channels == 4  # space-to-depth input


def test_fused_inference_equals_the_trained_graph():
    """fuse(): FPN folded, channels-last; same output up to float rounding (other kernels, other sums)."""
    torch.manual_seed(1)
    g = GhostDeblurGenerator(GeneratorConfig())
    with torch.no_grad():
        for p in g.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    g.eval()
    x = torch.rand(2, 1, 48, 64) * 2 - 1
    with torch.no_grad():
        ref = g(x)
        for layout in (torch.contiguous_format, torch.channels_last):
            out = g.to(memory_format=layout).fuse()(x)
            assert g._fused is not None and (ref - x).abs().mean() > 0.05
            d = (out - ref).abs()
            assert float(d.max()) < 1e-3 and float(d.mean()) < 1e-4  # 1e-3 = 0.13 grey levels
    g.train()
    assert g._fused is None  # training drops the folded weights


def test_ghost_v1_still_loads(tmp_path):
    g = GhostDeblurGeneratorV1(GeneratorConfigV1())
    p = save_generator(g, tmp_path / "v1.pt")
    g2, meta = load_generator(p)
    assert isinstance(g2, GhostDeblurGeneratorV1) and "arch" not in meta["config"]
    if V1.exists():
        fn = load_deblur_fn(V1)
        assert isinstance(fn.generator, GhostDeblurGeneratorV1)
        assert fn(np.full((40, 50), 128, np.uint8)).shape == (40, 50)


def test_one_training_step_reduces_loss():
    torch.manual_seed(0)
    g = GhostDeblurGenerator(GeneratorConfig())
    content = ContentLoss()
    y = torch.rand(4, 1, 32, 32) * 2 - 1
    x = torch.nn.functional.avg_pool2d(y, (1, 5), stride=1, padding=(0, 2))  # horizontally blurred
    opt = torch.optim.Adam(g.parameters(), lr=1e-3)
    with torch.no_grad():
        before = float(content(g(x), y)[0])
    logs = train_step(g, None, opt, None, content, x, y, adv_weight=0.0)
    with torch.no_grad():
        after = float(content(g(x), y)[0])
    assert logs["total"] == pytest.approx(before, rel=1e-4)
    assert after < before


def test_training_is_repeatable(tiny_sets, tmp_path):
    """Two tiny runs (same data, params, seed): identical weights and metrics; another seed differs."""
    a = tiny_sets[0]
    kw = dict(max_steps=6, steps_per_epoch=3, batch=4, adv_start=0.5, n_val_eval=6,
              generator={"widths": [8, 16, 24], "fpn": 8, "smooth": 8})
    c1 = train(a, tmp_path / "r1.pt", seed=5, **kw)
    c2 = train(a, tmp_path / "r2.pt", seed=5, **kw)
    c3 = train(a, tmp_path / "r3.pt", seed=6, **kw)
    assert c1["training"]["steps"] == 6 and c1["training"]["repeatable"] and c1["training"]["stopped_by"] == "max_steps"
    assert c1["weights_sha256"] == c2["weights_sha256"] != c3["weights_sha256"]
    assert c1["test_metrics"] == c2["test_metrics"]
    s1, s2 = (torch.load(tmp_path / f"r{i}.pt", weights_only=True)["state_dict"] for i in (1, 2))
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    log1, log2 = ((tmp_path / f"r{i}.train.jsonl").read_text().splitlines() for i in (1, 2))
    strip = lambda line: {k: v for k, v in json.loads(line).items() if k not in ("elapsed_s", "epoch_s")}  # noqa: E731
    assert [strip(x) for x in log1] == [strip(x) for x in log2] and len(log1) == 2
    assert torch.get_num_threads() == 1 and not torch.are_deterministic_algorithms_enabled()  # settings restored


def test_load_deblur_fn_round_trip_any_size(tmp_path):
    g = GhostDeblurGenerator(GeneratorConfig())
    p = save_generator(g, tmp_path / "g.pt")
    fn = load_deblur_fn(p)
    rng = np.random.default_rng(0)
    for shape in [(37, 53), (16, 16), (5, 130), (128, 128)]:
        crop = rng.integers(0, 256, size=shape, dtype=np.uint8)
        out = fn(crop)
        assert out.shape == shape and out.dtype == np.uint8
        assert np.abs(out.astype(int) - crop).max() <= 1  # untrained generator = identity
    with pytest.raises(ValueError):
        fn(np.zeros((8, 8, 3), np.uint8))


def _fixed_blurred_crops():
    """tag25h9, 49 px tags, streaks 14-20 px near horizontal (tests/synth_blur.py, not the dataset's renderer)."""
    rng = np.random.default_rng(1234)
    out = []
    for L in (14.0, 16.0, 18.0, 20.0):
        for k in range(3):
            ang = rng.uniform(-0.3, 0.3) + (np.pi if k % 2 else 0.0)
            b = L * np.array([np.cos(ang), np.sin(ang)])
            c = np.array([56.0, 56.0]) + rng.uniform(-0.5, 0.5, 2)
            gray, truth = render_blurred([(3 + k, 7, c, b, 0.0)], 112, 112, rng)
            out.append((gray, 3 + k, truth[0]))
    return out


def _fixed_dataset_crops(n: int = 40):
    """Crops from the dataset's renderer (no codec), streaks 14-20 px, decodable families, fixed seed."""
    p = DatasetParams(crop_px=96, max_blur_px=20.0, p_sharp=0.0, p_no_tag=0.0)
    rng = np.random.default_rng(20261214)
    out = []
    while len(out) < n:
        blurry, sharp, corners, m = render_sample(rng, p)
        fam = FAMILIES[FAMILY_NAMES[m["family"]]][1]
        if fam is not None and m["blur_px"] >= 14.0:
            out.append((blurry, fam, m["tag_id"], corners))
    return out


@pytest.mark.skipif(not SHIPPED.exists(), reason="no shipped model")
def test_shipped_model_raises_detection_without_wrong_ids():
    fn = load_deblur_fn(SHIPPED)
    raw = deb = 0
    errs = []
    for crop, fam, tid, corners in _fixed_dataset_crops():
        obs_raw = detect_crop(crop, fam)
        obs_deb = detect_crop(fn(crop), fam)
        assert all(i == tid for i, _ in obs_raw + obs_deb), "wrong id"
        raw += any(i == tid for i, _ in obs_raw)
        hit = [c for i, c in obs_deb if i == tid]
        if hit:
            deb += 1
            errs.append(np.linalg.norm(hit[0].mean(axis=0) - corners.mean(axis=0)))
    assert deb > raw
    # vs the mid-exposure centre: under non-uniform motion the streak midpoint differs from it
    assert np.median(errs) < 1.5 and max(errs) < 10.0

@pytest.mark.skipif(not SHIPPED.exists(), reason="no shipped model")
@pytest.mark.xfail(reason="ghost-v2 (2800 CPU steps; ghost-v1 alike) does not restore 49 px tags at 2-3 cells of "
                          "blur from tests/synth_blur.py (an independent renderer): 0 of 12, as raw", strict=True)  # an improved model must turn this into a real assertion
def test_shipped_model_on_independent_renders():
    fn = load_deblur_fn(SHIPPED)
    raw = deb = 0
    for gray, tid, truth in _fixed_blurred_crops():
        obs_raw, obs_deb = detect_crop(gray, "tag25h9"), detect_crop(fn(gray), "tag25h9")
        assert all(i == tid for i, _ in obs_raw + obs_deb), "wrong id"
        raw += any(i == tid for i, _ in obs_raw)
        deb += any(i == tid for i, _ in obs_deb)
    assert deb > raw


@pytest.mark.slow
@pytest.mark.skipif(not SHIPPED.exists(), reason="no shipped model")
def test_shipped_model_card_holds_on_its_own_test_split():
    """The card's claims recomputed, not re-read: the weights are the card's (sha256), and its
    test-split detection rates hold on the first 240 samples of test shard 0, regenerated
    (shards are deterministic in (seed, split, shard): the same bytes as the DVC-tracked set)."""
    from shakecam.deblur.dataset import SPLITS, generate_shard
    from shakecam.deblur.train import _state_sha256, evaluate

    card = json.loads(SHIPPED.with_suffix(".json").read_text())
    g, _ = load_generator(SHIPPED)
    assert _state_sha256(g) == card["weights_sha256"]
    assert SHIPPED.stat().st_size < 4 * 2 ** 20 and card["dataset"]["content_hash"] and card["git_commit"]
    p = DatasetParams()
    shard = generate_shard(p, card["dataset"]["seed"], SPLITS.index("test"), 0,
                           min(p.shard_size, card["dataset"]["counts"]["test"]))
    got = evaluate(g, shard, idx=np.arange(240))
    claimed = card["test_metrics"]
    n = got["n_detection_tags"]
    for key in ("detect_raw", "detect_deblurred"):
        sigma = np.sqrt(claimed[key] * (1 - claimed[key]) / n)  # binomial, this sample's size
        assert abs(got[key] - claimed[key]) < 3 * sigma, (key, got[key], claimed[key])
    assert got["detect_deblurred"] > got["detect_raw"]
    assert got["wrong_id_deblurred"] <= max(1, 3 * claimed["wrong_id_rate_deblurred"] * n)
