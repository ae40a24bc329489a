"""EconomicGrasp structure: parameter counts, official state-dict names/shapes, partition, checkpoint loading."""

import pytest
import torch

from modfl.errors import UserError
from modfl.models.economicgrasp import DESCRIPTION, build_model

MODULES = ["backbone", "graspable", "view", "cy_group", "grasp_head"]


def per_module_params(model):
    return {m: sum(p.numel() for k, p in model.named_parameters() if k.startswith(m + ".")) for m in MODULES}


@pytest.fixture(scope="module")
def official():
    torch.manual_seed(0)
    return build_model("official")


def test_official_parameter_counts(official):
    assert sum(p.numel() for p in official.parameters()) == 15_750_238
    assert per_module_params(official) == {"backbone": 14_646_816, "graspable": 1_539, "view": 416_556,
                                           "cy_group": 601_142, "grasp_head": 84_185}


def test_paper_parameter_counts():
    model = build_model("paper")
    assert sum(p.numel() for p in model.parameters()) == 3_191_658
    assert per_module_params(model) == {"backbone": 2_088_236, "graspable": 1_539, "view": 416_556,
                                        "cy_group": 601_142, "grasp_head": 84_185}
    assert len(model.state_dict()) == 260


def official_key_shapes() -> dict[str, tuple]:
    """The official checkpoint's keys and shapes, written out from the spec's table (independent of the model code)."""
    shapes: dict[str, tuple] = {}

    def bn(name, c):
        for s in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{name}.bn.{s}"] = (c,)
        shapes[f"{name}.bn.num_batches_tracked"] = ()

    def block(name, cin, planes):
        shapes[f"backbone.{name}.0.conv1.kernel"] = (27, cin, planes)
        bn(f"backbone.{name}.0.norm1", planes)
        shapes[f"backbone.{name}.0.conv2.kernel"] = (27, planes, planes)
        bn(f"backbone.{name}.0.norm2", planes)
        if cin != planes:
            shapes[f"backbone.{name}.0.downsample.0.kernel"] = (cin, planes)
            bn(f"backbone.{name}.0.downsample.1", planes)

    shapes["backbone.conv0p1s1.kernel"] = (125, 3, 32)
    bn("backbone.bn0", 32)
    enc = [("conv1p1s2", "bn1", 32), ("conv2p2s2", "bn2", 32), ("conv3p4s2", "bn3", 64), ("conv4p8s2", "bn4", 128)]
    for conv, b, c in enc:
        shapes[f"backbone.{conv}.kernel"] = (8, c, c)
        bn(f"backbone.{b}", c)
    block("block1", 32, 32)
    block("block2", 32, 64)
    block("block3", 64, 128)
    block("block4", 128, 256)
    for conv, b, cin in [("convtr4p16s2", "bntr4", 256), ("convtr5p8s2", "bntr5", 192),
                         ("convtr6p4s2", "bntr6", 192), ("convtr7p2s2", "bntr7", 192)]:
        shapes[f"backbone.{conv}.kernel"] = (8, cin, 192)
        bn(f"backbone.{b}", 192)
    block("block5", 320, 192)
    block("block6", 256, 192)
    block("block7", 224, 192)
    block("block8", 224, 192)
    shapes["backbone.final.kernel"] = (192, 512)
    shapes["backbone.final.bias"] = (1, 512)

    def conv1d(name, cout, cin):
        shapes[f"{name}.weight"] = (cout, cin, 1)
        shapes[f"{name}.bias"] = (cout,)

    conv1d("graspable.conv_graspable", 3, 512)
    conv1d("view.conv1", 512, 512)
    conv1d("view.conv2", 300, 512)
    for mlp, cin in [("mlps", 515), ("mlps2", 259)]:
        shapes[f"cy_group.{mlp}.layer0.conv.weight"] = (256, cin, 1, 1)
        bn(f"cy_group.{mlp}.layer0.bn", 256)
        shapes[f"cy_group.{mlp}.layer1.conv.weight"] = (256, 256, 1, 1)
        bn(f"cy_group.{mlp}.layer1.bn", 256)

    def attention(prefix, d):
        for i in range(4):
            shapes[f"{prefix}.msa.linears.{i}.weight"] = (d, d)
            shapes[f"{prefix}.msa.linears.{i}.bias"] = (d,)
        shapes[f"{prefix}.norm1.weight"] = (d,)
        shapes[f"{prefix}.norm1.bias"] = (d,)

    attention("cy_group.local_interaction_module", 259)
    for f in ("angle", "depth", "width", "score"):
        conv1d(f"grasp_head.conv_{f}_feature", 64, 256)
    attention("grasp_head.global_interaction_module", 64)
    for f, c in [("angle", 13), ("depth", 5), ("width", 1), ("score", 6)]:
        conv1d(f"grasp_head.conv_{f}", c, 64)
    return shapes


def test_state_dict_matches_official_names_and_shapes(official):
    expected = official_key_shapes()
    assert len(expected) == 260
    got = {k: tuple(v.shape) for k, v in official.state_dict().items()}
    assert got == expected


def test_bn_buffer_sizes(official):
    sd = official.state_dict()
    running = lambda prefix: sum(v.numel() for k, v in sd.items() if k.startswith(prefix) and "running_" in k)
    assert running("backbone.") == 9_536
    assert running("cy_group.") == 2_048


def test_loads_an_official_state_dict(official):
    g = torch.Generator().manual_seed(1)
    ckpt = {}
    for k, shape in official_key_shapes().items():
        if k.endswith("num_batches_tracked"):
            ckpt["module." + k] = torch.tensor(7)
        else:
            ckpt["module." + k] = torch.randn(shape, generator=g)
    official.load_official_state_dict(ckpt)
    sd = official.state_dict()
    for k, v in ckpt.items():
        assert torch.equal(sd[k[len("module."):]], v)


def test_checkpoint_of_another_preset_fails_clearly(official):
    paper_sd = build_model("paper").state_dict()
    with pytest.raises(UserError, match="shapes differ"):
        official.load_official_state_dict(paper_sd)
    broken = dict(official.state_dict())
    broken.pop("view.conv2.bias")
    broken["view.extra"] = torch.zeros(1)
    with pytest.raises(UserError, match="missing view.conv2.bias; unexpected view.extra"):
        official.load_official_state_dict(broken)


@pytest.mark.parametrize("preset", ["paper", "tiny"])  # official: test_official_partition_sizes
def test_partition_covers_state_dict(preset):
    model = build_model(preset)
    part = model.partition()
    assert part.names == tuple(MODULES)
    assigned = part.assign(model.state_dict().keys())
    assert sum(len(v) for v in assigned.values()) == len(model.state_dict())


def test_official_partition_sizes(official):
    rows = official.partition().sizes(official.state_dict(), (n for n, _ in official.named_parameters()))
    by = {r["module"]: r for r in rows}
    # parameters match the upstream counts; BN running statistics are the buffers (num_batches_tracked stays local)
    assert by["backbone"]["parameters"] == 14_646_816 and by["backbone"]["buffers"] == 9_536
    assert by["cy_group"]["parameters"] == 601_142 and by["cy_group"]["buffers"] == 2_048
    assert by["grasp_head"]["parameters"] == 84_185 and by["grasp_head"]["buffers"] == 0
    assert all(r["bytes"] == 4 * (r["parameters"] + r["buffers"]) for r in rows)
    assert [r["index"] for r in rows] == [1, 2, 3, 4, 5]


def test_build_model_rejects_unknown_names():
    with pytest.raises(UserError, match="unknown EconomicGrasp preset 'huge'"):
        build_model("huge")
    with pytest.raises(UserError, match="unknown EconomicGrasp knob"):
        build_model("tiny", planez=3)
    assert build_model("tiny", num_seeds=64).num_seeds == 64
    assert isinstance(DESCRIPTION, str) and "\n" not in DESCRIPTION


def test_tiny_keeps_the_architecture():
    tiny = build_model("tiny")
    official_names = set(official_key_shapes())
    assert set(tiny.state_dict()) == official_names
