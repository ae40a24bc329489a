"""graspnet-baseline structure: parameter counts, the official state-dict keys and shapes, partition, loading."""

import pytest
import torch

from modfl.core import plugins
from modfl.errors import UserError
from modfl.models.graspnet import build_model

PREFIXES = {"backbone": "view_estimator.backbone.", "approach": "view_estimator.vpmodule.",
            "crop": "grasp_generator.crop.", "operation": "grasp_generator.operation.",
            "tolerance": "grasp_generator.tolerance."}


@pytest.fixture(scope="module")
def official():
    torch.manual_seed(0)
    return build_model("official")


def official_key_shapes() -> dict[str, tuple]:
    """Keys and shapes of an official `model_state_dict`, written from the spec's tables (not from the model code)."""
    shapes: dict[str, tuple] = {}

    def shared_mlp(prefix, convs):
        for i, (cout, cin) in enumerate(convs):
            shapes[f"{prefix}.layer{i}.conv.weight"] = (cout, cin, 1, 1)
            for s in ("weight", "bias", "running_mean", "running_var"):
                shapes[f"{prefix}.layer{i}.bn.bn.{s}"] = (cout,)
            shapes[f"{prefix}.layer{i}.bn.bn.num_batches_tracked"] = ()

    bb = "view_estimator.backbone"
    shared_mlp(f"{bb}.sa1.mlp_module", [(64, 3), (64, 64), (128, 64)])
    shared_mlp(f"{bb}.sa2.mlp_module", [(128, 131), (128, 128), (256, 128)])
    shared_mlp(f"{bb}.sa3.mlp_module", [(128, 259), (128, 128), (256, 128)])
    shared_mlp(f"{bb}.sa4.mlp_module", [(128, 259), (128, 128), (256, 128)])
    shared_mlp(f"{bb}.fp1.mlp", [(256, 512), (256, 256)])
    shared_mlp(f"{bb}.fp2.mlp", [(256, 512), (256, 256)])
    shared_mlp("grasp_generator.crop.mlps", [(64, 3), (128, 64), (256, 128)])

    def head(prefix, convs):
        for i, (cout, cin) in enumerate(convs, start=1):
            shapes[f"{prefix}.conv{i}.weight"] = (cout, cin, 1)
            shapes[f"{prefix}.conv{i}.bias"] = (cout,)
        for i, (cout, _) in enumerate(convs[:2], start=1):
            for s in ("weight", "bias", "running_mean", "running_var"):
                shapes[f"{prefix}.bn{i}.{s}"] = (cout,)
            shapes[f"{prefix}.bn{i}.num_batches_tracked"] = ()

    head("view_estimator.vpmodule", [(256, 256), (302, 256), (302, 302)])
    head("grasp_generator.operation", [(128, 256), (128, 128), (36, 128)])
    head("grasp_generator.tolerance", [(128, 256), (128, 128), (12, 128)])
    return shapes


def test_parameter_counts(official):
    assert sum(p.numel() for p in official.parameters()) == 1_025_964
    per = {m: sum(p.numel() for k, p in official.named_parameters() if k.startswith(pre)) for m, pre in PREFIXES.items()}
    assert per == {"backbone": 641_856, "approach": 236_028, "crop": 42_048, "operation": 54_564, "tolerance": 51_468}
    sd = official.state_dict()
    assert len(sd) == 162
    assert sum(t.numel() for t in sd.values()) == 1_034_657
    assert sum(1 for k in sd if k.endswith("num_batches_tracked")) == 25


def test_state_dict_keys_and_shapes_match_the_spec(official):
    want = official_key_shapes()
    assert len(want) == 162
    got = {k: tuple(v.shape) for k, v in official.state_dict().items()}
    assert got == want


def test_loads_an_official_style_state_dict_by_name(official):
    g = torch.Generator().manual_seed(5)
    sd = {}
    for k, shape in official_key_shapes().items():
        sd["module." + k] = (torch.randint(0, 100, shape, generator=g) if k.endswith("num_batches_tracked")
                             else torch.randn(shape, generator=g))
    model = build_model("tiny")  # presets share the widths, so an official checkpoint loads into the CPU preset
    model.load_official_state_dict(sd)
    own = model.state_dict()
    for k, v in sd.items():
        assert torch.equal(own[k[len("module."):]], v), k


def test_bad_checkpoints_fail_with_one_line(official):
    sd = {k: v.clone() for k, v in official.state_dict().items()}
    sd["view_estimator.vpmodule.conv2.weight"] = torch.zeros(300, 256, 1)
    with pytest.raises(UserError, match="shapes differ"):
        build_model("tiny").load_official_state_dict(sd)
    sd = {k: v for k, v in official.state_dict().items() if "tolerance" not in k}
    with pytest.raises(UserError, match="missing grasp_generator.tolerance"):
        build_model("tiny").load_official_state_dict(sd)


def test_partition_covers_every_tensor_in_order(official):
    part = official.partition()
    assert [m.name for m in part.modules] == list(PREFIXES)
    for key in official.state_dict():
        owners = [m.name for m in part.modules if m.owns(key)]
        assert owners == [next(n for n, p in PREFIXES.items() if key.startswith(p))], key


def test_plugin_registered_with_its_collate_and_hints():
    spec = plugins.load("models", "graspnet")
    assert spec.task == "gpd" and spec.default_preset == "tiny" and set(spec.presets) == {"tiny", "official"}
    model = spec.factory("tiny")
    assert spec.task_hints(model) == {"num_points": model.num_points, "label_format": "graspnet"}
    assert spec.collate is not None
    assert spec.factory("official", num_points=None).num_points == 20000
    with pytest.raises(UserError, match="unknown graspnet preset"):
        spec.factory("paper")
