"""FFB6D network (kpgen.model.net.ffb6d): shapes, parameter count, gradients, fusion switches,
determinism, backbone loading and the in-model RGB normalisation. CPU only, fast."""

from __future__ import annotations

import math

import pytest
import torch

from kpgen.model.net.config import FFB6DConfig
from kpgen.model.net.ffb6d import FFB6D, OFFICIAL_YCB_PARAMETERS, describe, parameter_counts
from kpgen.model.net.inputs import FFB6DInputs
from random_inputs import random_inputs
from kpgen.model.net.resnet import load_backbone, resnet34

TINY_HW, TINY_N = (64, 80), 1024
YCB_HW, YCB_N = (120, 160), 1024


@pytest.fixture(scope="module")
def tiny_inputs():
    cfg = FFB6DConfig.tiny()
    return random_inputs(cfg, 2, *TINY_HW, TINY_N, generator=1)


@pytest.fixture(scope="module")
def ycb_model():
    torch.manual_seed(0)
    return FFB6D(FFB6DConfig.ycb()).eval()


def _official_ycb_count() -> int:
    """The official FFB6D (ethnhe/FFB6D, YCB: 22 classes, 8 keypoints) counted layer by layer
    from its architecture, independently of our modules."""
    def cbn(i, o):  # 1x1 conv without bias + BatchNorm (pt_utils Conv1d/Conv2d bn=True)
        return i * o + 2 * o

    resnet = 21_797_672 - (512 * 1000 + 1000)  # torchvision resnet34 minus fc
    psp = 4 * 512 * 512 + (5 * 512 * 1024 + 1024)
    up = sum(i * o * 9 + o + 2 * o + 1 for i, o in ((1024, 256), (256, 64), (64, 64)))
    final = 64 * 64 + 64  # one `final` 1x1 conv, shared by two stages

    def drb(d_in, d):
        h = d // 2
        lfa = cbn(10, h) + d * d + cbn(d, h) + cbn(h, h) + d * d + cbn(d, d)
        return cbn(d_in, h) + lfa + cbn(d, 2 * d) + cbn(d_in, 2 * d)

    enc, d_in = cbn(9, 8), 8
    for d in (32, 64, 128, 256):
        enc, d_in = enc + drb(d_in, d), 2 * d
    dec = cbn(768, 256) + cbn(384, 128) + cbn(192, 64) + cbn(128, 64)
    fusion = sum(cbn(r, p) + cbn(2 * p, p) + cbn(p, r) + cbn(2 * r, r) for r, p in
                 ((64, 64), (128, 128), (512, 256), (1024, 512), (256, 256), (64, 128), (64, 64)))
    heads = sum(3 * cbn(128, 128) + 128 * o + o for o in (22, 3, 24))
    return resnet + psp + up + final + enc + dec + fusion + heads


def _check_outputs(out, b, cfg, n):
    assert set(out) == {"seg", "center_offset", "keypoint_offset"}
    assert out["seg"].shape == (b, cfg.n_classes, n)
    assert out["center_offset"].shape == (b, n, 3)
    assert out["keypoint_offset"].shape == (b, cfg.n_keypoints, n, 3)
    for v in out.values():
        assert v.dtype == torch.float32 and torch.isfinite(v).all()


def test_tiny_shapes(tiny_inputs):
    cfg = FFB6DConfig.tiny()
    tiny_inputs.check(cfg, check_ranges=True)
    with torch.no_grad():
        out = FFB6D(cfg).eval()(tiny_inputs)
    _check_outputs(out, 2, cfg, TINY_N)


def test_the_network_stages_follow_the_one_fusion_table(ycb_model):
    """Each CNN stage gives the map size of its row of FUSIONS, and the input pipeline, the
    configuration and the validation read the same rows."""
    from kpgen.model.data.pipeline import InputConfig
    from kpgen.model.net.config import pipeline_config
    from kpgen.model.stages import FUSIONS

    h, w = YCB_HW
    stages = ycb_model.config.fusion_stages(h, w)
    x = ycb_model.resnet.stem(torch.zeros(1, 3, h, w))
    with torch.no_grad():
        for s, (fusion, stage) in enumerate(zip(FUSIONS, stages, strict=True)):
            x = ycb_model.rgb_stage(s, x)
            assert tuple(x.shape[2:]) == stage["map_size"] == (h // fusion.stride, w // fusion.stride)
            assert (stage["name"], stage["point_level"]) == (fusion.name, fusion.point_level)
    inputs = pipeline_config(ycb_model.config)
    pairs = [(st["stride"], st["point_level"]) for st in stages]
    assert list(inputs.enc_fusions + inputs.dec_fusions) == pairs
    assert inputs.enc_fusions == InputConfig().enc_fusions and inputs.dec_fusions == InputConfig().dec_fusions
    assert inputs.stage_sizes == ycb_model.config.point_counts()


def test_ycb_shapes_small_image(ycb_model):
    cfg = ycb_model.config
    inputs = random_inputs(cfg, 1, *YCB_HW, YCB_N, generator=2)
    inputs.check(cfg, check_ranges=True)
    with torch.no_grad():
        out = ycb_model(inputs)
    _check_outputs(out, 1, cfg, YCB_N)


def test_ycb_parameter_count(ycb_model):
    assert _official_ycb_count() == OFFICIAL_YCB_PARAMETERS
    counts = parameter_counts(ycb_model)
    print("\nFFB6D YCB parameters:", {k: f"{v:,}" for k, v in counts.items()})
    total = sum(p.numel() for p in ycb_model.parameters() if p.requires_grad)
    assert counts["total"] == total
    assert sum(v for k, v in counts.items() if k != "total") == total
    assert abs(total - OFFICIAL_YCB_PARAMETERS) <= 0.005 * OFFICIAL_YCB_PARAMETERS
    # the only deviation in size: a separate 1x1 conv instead of the shared `final` block
    assert total - OFFICIAL_YCB_PARAMETERS == 64 * 64 + 64
    assert counts["resnet"] == 21_284_672
    assert counts["fusion"] == 5_199_616
    # LineMOD differs only in the segmentation head's last layer (2 instead of 22 classes)
    lm = parameter_counts(FFB6D(FFB6DConfig.linemod()))["total"]
    assert total - lm == 20 * 128 + 20
    table = describe(FFB6DConfig.tiny())
    for name in ("resnet", "psp", "randla_encoder", "randla_decoder", "fusion", "heads", "total"):
        assert name in table


def test_forward_backward_tiny(tiny_inputs):
    torch.manual_seed(0)
    cfg = FFB6DConfig.tiny()
    model = FFB6D(cfg).train()
    out = model(tiny_inputs)
    labels = torch.randint(0, cfg.n_classes, (2, TINY_N), generator=torch.Generator().manual_seed(0))
    loss = (torch.nn.functional.cross_entropy(out["seg"], labels)
            + out["center_offset"].abs().mean() + out["keypoint_offset"].abs().mean())
    loss.backward()
    params = list(model.named_parameters())
    assert params
    for name, p in params:
        assert p.requires_grad
        assert p.grad is not None, f"{name} got no gradient"
        assert torch.isfinite(p.grad).all(), f"{name} has a non-finite gradient"
    assert sum(float(p.grad.abs().sum()) for _, p in params) > 0


def _hook_output(module, store, key):
    return module.register_forward_hook(lambda m, i, o: store.__setitem__(key, o.detach().clone()))


def test_fusion_switches(tiny_inputs):
    cfg = FFB6DConfig.tiny()
    full = parameter_counts(FFB6D(cfg))
    off = parameter_counts(FFB6D(cfg.without_fusion()))
    assert off["fusion"] == 0
    assert off["total"] == full["total"] - full["fusion"]
    for k in ("resnet", "psp", "randla_encoder", "randla_decoder", "heads"):
        assert off[k] == full[k]
    r2p_only = parameter_counts(FFB6D(cfg.replace(fuse_p2r=False)))["fusion"]
    p2r_only = parameter_counts(FFB6D(cfg.replace(fuse_r2p=False)))["fusion"]
    assert 0 < r2p_only < full["fusion"] and 0 < p2r_only < full["fusion"]
    assert r2p_only + p2r_only == full["fusion"]
    enc_only = parameter_counts(FFB6D(cfg.replace(fuse_decoder=False)))["fusion"]
    dec_only = parameter_counts(FFB6D(cfg.replace(fuse_encoder=False)))["fusion"]
    assert enc_only + dec_only == full["fusion"]
    # one encoder stage off removes exactly that stage's four layers
    cr, cp = cfg.rgb_encoder_channels[1], cfg.point_channels[1]
    stage1 = (cr * cp + 2 * cp) + (2 * cp * cp + 2 * cp) + (cp * cr + 2 * cr) + (2 * cr * cr + 2 * cr)
    one_off = parameter_counts(FFB6D(cfg.replace(fuse_encoder=(True, False, True, True))))
    assert full["fusion"] - one_off["fusion"] == stage1

    def run(c, rgb_scale=1.0):
        torch.manual_seed(0)
        m = FFB6D(c).eval()
        store = {}
        h1 = _hook_output(m.psp.final_conv, store, "pix")
        h2 = _hook_output(m.decoder[3], store, "pts")
        x = tiny_inputs
        if rgb_scale != 1.0:
            x = FFB6DInputs(**{**vars(tiny_inputs), "rgb": tiny_inputs.rgb * rgb_scale})
        with torch.no_grad():
            out = m(x)
            h1.remove()
            h2.remove()
            alone = m.rgb_branch(x.rgb)
        return out, store, alone

    # no point-to-pixel fusion: the pixel features are those of the RGB branch alone
    for c in (cfg.without_fusion(), cfg.replace(fuse_p2r=False)):
        _, store, alone = run(c)
        assert torch.allclose(store["pix"], alone, atol=1e-6)
    _, store, alone = run(cfg)
    assert not torch.allclose(store["pix"], alone, atol=1e-4)
    # no pixel-to-point fusion: the point features do not depend on the image
    _, a, _ = run(cfg.replace(fuse_r2p=False))
    _, b, _ = run(cfg.replace(fuse_r2p=False), rgb_scale=0.5)
    assert torch.allclose(a["pts"], b["pts"], atol=1e-6)
    _, a, _ = run(cfg)
    _, b, _ = run(cfg, rgb_scale=0.5)
    assert not torch.allclose(a["pts"], b["pts"], atol=1e-4)
    # switched-off fusion needs no fusion indices at all
    none7 = [None] * 7
    with torch.no_grad():
        FFB6D(cfg.without_fusion()).eval()(
            FFB6DInputs(**{**vars(tiny_inputs), "r2p": none7, "p2r": none7}))
        with pytest.raises(ValueError, match=r"r2p\[0\] is None"):
            FFB6D(cfg).eval()(FFB6DInputs(**{**vars(tiny_inputs), "r2p": none7}))
    # stage switches leave the outputs' shapes alone but change the values
    out_full, _, _ = run(cfg)
    out_off, _, _ = run(cfg.without_fusion())
    assert out_off["seg"].shape == out_full["seg"].shape
    assert not torch.allclose(out_off["seg"], out_full["seg"])


def test_same_seed_same_output():
    cfg = FFB6DConfig.tiny()
    a = random_inputs(cfg, 1, *TINY_HW, TINY_N, generator=7)
    b = random_inputs(cfg, 1, *TINY_HW, TINY_N, generator=7)
    c = random_inputs(cfg, 1, *TINY_HW, TINY_N, generator=8)
    for f in ("rgb", "points", "choose"):
        assert torch.equal(getattr(a, f), getattr(b, f))
    assert not torch.equal(a.points, c.points)
    for name in ("xyz", "neighbors", "pool", "up", "r2p", "p2r"):
        for x, y in zip(getattr(a, name), getattr(b, name)):
            assert torch.equal(x, y)
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        with torch.no_grad():
            outs.append(FFB6D(cfg).eval()(a))
    for k in outs[0]:
        assert torch.equal(outs[0][k], outs[1][k])


def test_random_inputs_are_valid_knn(tiny_inputs):
    x, cfg = tiny_inputs, FFB6DConfig.tiny()
    n = cfg.point_counts(TINY_N)
    assert x.point_counts() == n
    assert torch.equal(x.xyz[0], x.points[..., :3])
    for i in range(4):
        self_idx = torch.arange(n[i]).expand(2, n[i])
        assert torch.equal(x.neighbors[i][..., 0], self_idx)  # self first
        # brute-force check of one neighbour list
        d = (x.xyz[i][0, 5] - x.xyz[i][0]).norm(dim=-1)
        assert set(d.topk(cfg.k_neighbors, largest=False).indices.tolist()) == \
            set(x.neighbors[i][0, 5].tolist())
        # level i+1 points are level-i points
        d_sub = torch.cdist(x.xyz[i + 1], x.xyz[i], compute_mode="donot_use_mm_for_euclid_dist").amin(dim=2)
        assert float(d_sub.max()) < 1e-6
    # points sit on their pixels: choose indexes the full XYZ map
    h, w = TINY_HW
    v, u = x.choose // w, x.choose % w
    assert int(v.max()) < h and int(u.max()) < w
    with pytest.raises(ValueError, match="neighbors"):
        FFB6DInputs(**{**vars(x), "neighbors": [t[..., :8] for t in x.neighbors]}).check(cfg)


def _torchvision_resnet34_keys() -> list[str]:
    """torchvision's resnet34 state-dict keys, spelled out independently of our module."""
    bn = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    keys = ["conv1.weight"] + [f"bn1.{s}" for s in bn]
    for layer, blocks in zip(range(1, 5), (3, 4, 6, 3)):
        for b in range(blocks):
            p = f"layer{layer}.{b}."
            keys += [p + "conv1.weight"] + [p + "bn1." + s for s in bn]
            keys += [p + "conv2.weight"] + [p + "bn2." + s for s in bn]
            if b == 0 and layer > 1:
                keys += [p + "downsample.0.weight"] + [p + "downsample.1." + s for s in bn]
    return keys + ["fc.weight", "fc.bias"]


def test_load_backbone_round_trip(tmp_path, ycb_model):
    torch.manual_seed(5)
    src = resnet34()
    state = {k: v.clone() for k, v in src.state_dict().items()}
    for k, v in state.items():
        if v.is_floating_point():
            v.copy_(torch.randn_like(v))
    state["fc.weight"] = torch.randn(1000, 512)
    state["fc.bias"] = torch.randn(1000)
    assert sorted(state) == sorted(_torchvision_resnet34_keys())
    path = tmp_path / "resnet34.pth"
    torch.save(state, path)
    model = FFB6D(FFB6DConfig.ycb())
    assert load_backbone(model, path) is model
    for k, v in model.resnet.state_dict().items():
        assert torch.equal(v, state[k]), k
    # an old torchvision file without num_batches_tracked loads as well
    old = tmp_path / "old.pth"
    torch.save({k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}, old)
    load_backbone(resnet34(), old)
    # wrong files fail naming the file
    bad = tmp_path / "bad.pth"
    torch.save({k: v for k, v in state.items() if not k.startswith("layer4.2.")}, bad)
    with pytest.raises(ValueError, match=r"bad\.pth.*missing keys: layer4\.2\."):
        load_backbone(model, bad)
    wrong = tmp_path / "wrong.pth"
    torch.save({**state, "conv1.weight": torch.zeros(64, 3, 3, 3)}, wrong)
    with pytest.raises(ValueError, match=r"wrong\.pth.*shape mismatches: conv1\.weight"):
        load_backbone(model, wrong)
    with pytest.raises(FileNotFoundError, match="nowhere.pth"):
        load_backbone(model, tmp_path / "nowhere.pth")


def test_rgb_normalisation_reaches_first_conv(tiny_inputs):
    cfg = FFB6DConfig.tiny()
    model = FFB6D(cfg).eval()
    seen = {}
    model.resnet.conv1.register_forward_pre_hook(lambda m, args: seen.__setitem__("x", args[0]))
    x = FFB6DInputs(**{**vars(tiny_inputs), "rgb": torch.full_like(tiny_inputs.rgb, 0.5)})
    with torch.no_grad():
        model(x)
    mean, std = torch.tensor(cfg.rgb_mean), torch.tensor(cfg.rgb_std)
    expected = ((0.5 - mean) / std).view(1, 3, 1, 1).expand_as(seen["x"])
    assert torch.allclose(seen["x"], expected, atol=1e-6)
    # random [0, 1] colours arrive at the conv roughly zero-mean with ImageNet-sized range;
    # raw 0-255 values would arrive hundreds of times larger
    with torch.no_grad():
        model(tiny_inputs)
    assert float(seen["x"].abs().max()) < 3.0
    assert math.isclose(float(seen["x"][:, 0].mean()), (0.5 - 0.485) / 0.229, abs_tol=0.05)
