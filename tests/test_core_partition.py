import pytest
import torch

from modfl.core.partition import ModulePartition
from modfl.errors import ConfigError, PartitionError
from modfl.models.toy import build


def part5():
    return ModulePartition.from_prefixes([(n, n + ".") for n in ("backbone", "graspable", "view", "cy_group", "grasp_head")])


def test_resolve_m_notation_indices_and_names():
    p = part5()
    assert p.resolve("35") == ("view", "grasp_head")
    assert p.resolve("m35") == ("view", "grasp_head")
    assert p.resolve("5,3") == ("view", "grasp_head")
    assert p.resolve("grasp_head,backbone") == ("backbone", "grasp_head")
    assert p.resolve("2345") == ("graspable", "view", "cy_group", "grasp_head")
    assert p.resolve([1, "view"]) == ("backbone", "view")
    assert p.notation(("view", "grasp_head")) == "m35"
    assert p.index("backbone") == 1


@pytest.mark.parametrize("bad,msg", [("6", "out of range"), ("0", "out of range"), ("heads", "unknown module 'heads'"),
                                     ("33", "selected twice"), ("", "empty")])
def test_resolve_errors_name_the_problem(bad, msg):
    with pytest.raises(ConfigError, match=msg):
        part5().resolve(bad)


def test_assign_reports_orphans_and_doubles():
    p = ModulePartition.from_prefixes([("a", "enc."), ("b", ("enc.fc.", "head."))])
    with pytest.raises(PartitionError) as e:
        p.assign(["enc.w", "enc.fc.w", "head.b", "stray.w"])
    text = str(e.value)
    assert "stray.w" in text and "enc.fc.w (a and b)" in text


def test_sizes_count_float_tensors_only_and_json_roundtrip():
    m = build("tiny")
    p = m.partition()
    sd = m.state_dict()
    rows = p.sizes(sd, (n for n, _ in m.named_parameters()))
    assert [r["index"] for r in rows] == [1, 2, 3, 4, 5]
    # encoder: Linear(16,32) + BN(32) weight,bias (parameters), running_mean,running_var (buffers);
    # num_batches_tracked (int64) excluded
    assert rows[0]["parameters"] == 16 * 32 + 32 + 2 * 32
    assert rows[0]["buffers"] == 2 * 32
    assert rows[0]["bytes"] == (rows[0]["parameters"] + rows[0]["buffers"]) * 4
    assert rows[2]["buffers"] == 0
    assert "encoder.1.num_batches_tracked" not in p.keys_of(sd, ["encoder"])
    assert "encoder.1.num_batches_tracked" in p.keys_of(sd, ["encoder"], travelling_only=False)
    assert ModulePartition.from_json(p.to_json()) == p


def test_duplicate_names_rejected():
    with pytest.raises(PartitionError, match="duplicate"):
        ModulePartition.from_prefixes([("a", "x."), ("a", "y.")])
