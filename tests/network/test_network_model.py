"""SLPRNet shapes, gradients, training-mode behaviour and torch.export of the inference forward."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from slprnet.network.losses import LossConfig, slpr_losses
from slprnet.network.model import SLPRNet, SLPRNetConfig
from slprnet.network.ops import gather_points
from slprnet.network.pointnet2 import PointNet2, PointNet2Config
from slprnet.network.sampler import LearnedSampler, geometric_sample, normal_variation, normalize_cloud
from slprnet.network.symmetry import SymmetryTable

torch.set_num_threads(1)

TINY = SLPRNetConfig(
    num_points=256,
    num_samples=64,
    sampler_encoder=(16, 32),
    sampler_decoder=(32,),
    pointnet2=PointNet2Config.from_dict(
        {
            "sa": [
                {"npoint": 32, "radius": 0.3, "nsample": 8, "mlp": [16]},
                {"npoint": 8, "radius": 0.6, "nsample": 8, "mlp": [32]},
            ],
            "fp": [[32], [24]],
        }
    ),
    head_hidden=(16,),
)
C = 2
OUTPUTS = {"sample_index", "class_logits", "center", "rotation", "visibility"}


def _points(b: int = 2, n: int = 256, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, n, 3, generator=torch.Generator().manual_seed(seed)) * 0.5 + torch.tensor(
        [0, 0, 1.0]
    )


def _targets(points: torch.Tensor, seed: int = 1) -> dict[str, torch.Tensor]:
    b, n, _ = points.shape
    g = torch.Generator().manual_seed(seed)
    cls = torch.randint(0, C + 1, (b, n), generator=g)
    return {
        "class_id": cls,
        "visibility": torch.where(cls > 0, torch.rand(b, n, generator=g), 0.0),
        "R": torch.eye(3).expand(b, n, 3, 3).contiguous(),
        "t": points + 0.02,
    }


def _table() -> SymmetryTable:
    return SymmetryTable.from_arrays(
        [np.eye(3)[None], None], [None, [0, 0, 1]], [False, True], np.full((2, 3), 1e-3), [0.1, 0.1]
    )


@pytest.mark.parametrize("sampler", ["learned", "fps", "random", "gs"])
@pytest.mark.parametrize("rotation", ["euler", "6d"])
def test_eval_outputs_follow_the_contract(sampler: str, rotation: str) -> None:
    model = SLPRNet(dataclasses.replace(TINY, sampler=sampler, rotation=rotation), C).eval()
    pts = _points()
    with torch.no_grad():
        out = model(pts)
    assert set(out) == OUTPUTS
    b, k = 2, TINY.num_samples
    assert out["sample_index"].shape == (b, k) and out["sample_index"].dtype == torch.int64
    assert out["class_logits"].shape == (b, k, C + 1)
    assert out["center"].shape == (b, k, 3)
    assert out["rotation"].shape == (b, k, 3, 3)
    assert out["visibility"].shape == (b, k)
    assert ((out["visibility"] >= 0) & (out["visibility"] <= 1)).all()
    for i in range(b):
        assert len(set(out["sample_index"][i].tolist())) == k
    R = out["rotation"]
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), atol=1e-5)
    # Centres start near the sampled points (offsets are initialised small).
    sampled = gather_points(pts, out["sample_index"])
    assert (out["center"] - sampled).norm(dim=-1).max() < 0.5


def test_learned_sampler_shapes_and_gradient() -> None:
    sampler = LearnedSampler(16, (8, 16), (16,))
    pts = _points(3, 100).requires_grad_(True)
    gen = sampler(pts)
    assert gen.shape == (3, 16, 3)
    gen.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in sampler.parameters())


def test_learned_sampler_resizes_from_a_trained_one() -> None:
    # The sampling ablation's warm start at another K: same encoder and hidden layers, the output triples
    # of a subset of the trained points (K smaller) or of all of them, repeated and nudged (K larger).
    torch.manual_seed(0)
    trained = LearnedSampler(8, (8, 16), (16,)).eval()
    cloud = torch.randn(2, 64, 3)
    before = trained(cloud)
    for k in (4, 12):
        resized = LearnedSampler(k, (8, 16), (16,))
        state = {n: v for n, v in trained.state_dict().items() if not n.startswith("out.")}
        resized.load_state_dict(state, strict=False)
        resized.resize_from(trained.out.weight, trained.out.bias, torch.Generator().manual_seed(1))
        after = resized.eval()(cloud)
        assert after.shape == (2, k, 3)
        # Each new point is one of the trained points (K smaller), or a copy within the nudge (K larger).
        gap = torch.cdist(after, before).amin(dim=2)
        scale = normalize_cloud(cloud)[2].max()
        assert gap.max() < (1e-5 if k < 8 else 0.06 * float(scale)), (k, gap.max())
        if k < 8:
            assert len({tuple(p) for p in after[0].round(decimals=5).tolist()}) == k  # distinct points
        else:
            assert torch.allclose(after[:, :8], before, atol=1e-5)
    with pytest.raises(ValueError, match=r"resize_from needs weight \[3 k0, 16\], got \(8, 16\)"):
        LearnedSampler(4, (8, 16), (16,)).resize_from(torch.zeros(8, 16), torch.zeros(8))


def test_pointnet2_shapes_and_gradient() -> None:
    net = PointNet2(TINY.pointnet2)
    pts = _points(2, 64)
    feats = net(pts)
    assert feats.shape == (2, 24, 64)
    feats.square().mean().backward()
    assert all(p.grad is not None for p in net.parameters())
    assert sum(float(p.grad.abs().sum()) for p in net.parameters() if p.grad is not None) > 0


def _grad_norms(model: SLPRNet, loss: torch.Tensor) -> dict[str, float]:
    model.zero_grad(set_to_none=True)
    loss.backward()
    norms: dict[str, float] = {}
    for name, p in model.named_parameters():
        part = name.split(".")[0]
        g = 0.0 if p.grad is None else float(p.grad.norm())
        norms[part] = norms.get(part, 0.0) + g
    return norms


@pytest.mark.parametrize("pose_input", ["straight_through", "generated", "matched"])
def test_task_gradient_reaches_the_sampler_only_when_configured(pose_input: str) -> None:
    model = SLPRNet(dataclasses.replace(TINY, pose_input=pose_input), C).train()
    pts = _points()
    out = model(pts)
    assert {"generated", "label_index", "pose_points", "nearest_input", "nearest_generated"} <= set(out)
    if pose_input == "generated":
        assert torch.equal(out["pose_points"], out["generated"])
        assert torch.equal(out["label_index"], out["nearest_input"])
    else:
        # The pose network sees exactly the matched real points.
        assert torch.equal(out["pose_points"], gather_points(pts, out["sample_index"]))
        assert torch.equal(out["label_index"], out["sample_index"])
    losses = slpr_losses(out, pts, _targets(pts), _table(), LossConfig())
    norms = _grad_norms(model, losses["L_pr"])
    assert norms["backbone"] > 0 and norms["heads"] > 0
    if pose_input == "matched":
        assert norms["sampler"] == 0.0
    else:
        assert norms["sampler"] > 0.0
    # The full loss trains every part.
    out = model(pts)
    norms = _grad_norms(model, slpr_losses(out, pts, _targets(pts), _table(), LossConfig())["loss"])
    assert all(v > 0 for v in norms.values())


def test_return_aux_in_eval_uses_matched_points() -> None:
    model = SLPRNet(dataclasses.replace(TINY, pose_input="generated"), C).eval()
    pts = _points()
    with torch.no_grad():
        plain = model(pts)
        aux = model(pts, return_aux=True)
    assert torch.equal(aux["pose_points"], gather_points(pts, plain["sample_index"]))
    assert torch.equal(aux["center"], plain["center"])


def test_export_of_inference_forward_matches_eager() -> None:
    model = SLPRNet(TINY, C).eval()
    pts = _points()
    batch = torch.export.Dim("batch", min=1, max=64)
    exported = torch.export.export(model, (pts,), dynamic_shapes={"points": {0: batch}})
    other = _points(3, 256, seed=7)
    with torch.no_grad():
        ref = model(other)
    got = exported.module()(other)
    assert set(got) == OUTPUTS
    assert torch.equal(got["sample_index"], ref["sample_index"])
    for key in OUTPUTS - {"sample_index"}:
        assert torch.allclose(got[key], ref[key], atol=1e-5), key
    # The PointNet++ FPS stays a loop in the graph.
    graph = exported.graph_module
    names = [str(n.target) for m in graph.modules() for n in getattr(m, "graph", graph.graph).nodes]
    assert any("while_loop" in t for t in names)


def test_config_round_trip_and_errors() -> None:
    d = TINY.to_dict()
    assert SLPRNetConfig.from_dict(d) == TINY
    with pytest.raises(ValueError, match="unknown keys"):
        SLPRNetConfig.from_dict({**d, "num_sample": 3})
    with pytest.raises(ValueError, match="sampler must be one of"):
        dataclasses.replace(TINY, sampler="curvature")
    with pytest.raises(ValueError, match="rotation"):
        dataclasses.replace(TINY, rotation="quaternion")
    with pytest.raises(ValueError, match="first PointNet"):
        dataclasses.replace(TINY, num_samples=16)
    with pytest.raises(ValueError, match=r"\[B,N,3\]"):
        SLPRNet(TINY, C)(torch.zeros(2, 256))


def test_geometry_sampling_prefers_curved_regions() -> None:
    # A flat floor with a ridge (two planes meeting at 90 degrees) across its middle.
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-1, 1, (600, 2)), np.zeros(600)]
    u, v = rng.uniform(0, 0.3, 200), rng.uniform(-1, 1, 200)
    ridge = np.r_[np.c_[u, v, 0.3 - u], np.c_[-u, v, 0.3 - u]]
    pts = torch.tensor(np.r_[floor, ridge][None], dtype=torch.float32)
    variation = torch.rad2deg(normal_variation(pts, neighbours=12))[0].numpy()
    assert float(np.median(variation[:600][np.abs(floor[:, 0]) > 0.5])) < 5.0  # far from the ridge
    assert float(np.median(variation[600:][np.r_[u, u] < 0.03])) > 20.0  # along the crest
    curved = variation > 25.0
    idx = geometric_sample(pts, 100, threshold_deg=25.0, geometry_share=0.6, neighbours=12)[0]
    assert len(set(idx.tolist())) == 100
    assert int(curved[idx.numpy()].sum()) == min(60, int(curved.sum()))
    with pytest.raises(ValueError, match=r"\[B, N, 3\]"):
        normal_variation(torch.zeros(10, 3))
    with pytest.raises(ValueError, match="k must be in"):
        geometric_sample(pts, 0)
