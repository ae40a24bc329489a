"""Building a run's task and its client nodes: the one place the memory engine, a file-drop robot and a Flower
ClientApp turn a resolved config into `ClientNode`s (docs/architecture.md, "How a run is assembled").

The server side (`modfl.session`) builds the task once, for evaluation and, on the in-process engine, for every
client's node; a client program (`modfl drop client`, a Flower node) builds the model and the task from the
federation's config and its own data (`ClientData`) and keeps only its node.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch

from modfl.core import plugins
from modfl.core.attack import Attack, parse_attack
from modfl.core.codec import Codecs
from modfl.core.codecspec import parse_codecs
from modfl.core.coding import ClientCoding, KeySpace
from modfl.core.partition import is_travelling
from modfl.core.privacy import local_noise
from modfl.core.transport import ClientNode
from modfl.errors import UserError


def knobs(section: Mapping[str, Any]) -> dict[str, Any]:
    """A config table's plugin parameters (everything but the plugin's name and preset)."""
    return {k: v for k, v in section.items() if k not in ("name", "preset")}


def model_hints(mspec, model) -> dict:
    """What a task learns from the built model: the plugin's task_hints plus its collate (ModelSpec.collate)."""
    hints = dict(mspec.task_hints(model)) if mspec.task_hints is not None else {}
    if mspec.collate is not None:
        hints["collate"] = mspec.collate
    return hints


def build_task(config: Mapping[str, Any], mspec, model, num_clients: int, **overrides):
    """The run's task from its config; `overrides` replace task knobs (a robot's own `data_root`). When the model
    gives hints (`ModelSpec.task_hints`, `collate`) the factory gets them as `hints=` - the one call form, since a
    model names the task it serves (docs/plugins.md)."""
    tspec = plugins.load("tasks", config["task"]["name"])
    task_kwargs = {**knobs(config["task"]), **overrides}
    hints = model_hints(mspec, model)
    if hints:
        task_kwargs["hints"] = hints
    return tspec.factory(num_clients=num_clients, seed=int(config["run"]["seed"]), **task_kwargs)


def run_codecs(config: Mapping[str, Any], partition=None) -> Codecs:
    """A run's codecs from its `[codec]` table (none when it has none); module names checked against `partition`."""
    return parse_codecs(config.get("codec"), partition.names if partition is not None else None)


def client_coding(config: Mapping[str, Any], partition, state) -> ClientCoding | None:
    """A client's codec state for this run's codecs (None without codecs)."""
    codecs = run_codecs(config, partition)
    if not codecs.active:
        return None
    key_module = {k: partition.module_of(k) for k, v in state.items() if is_travelling(v)}
    return ClientCoding(codecs, KeySpace(state, key_module), state, partition.names)


def make_node(config: Mapping[str, Any], task, index: int, model, partition, state, device: str,
              client_id: int | None = None) -> ClientNode:
    """Client `index` of `task` as a node; `client_id` (default `index`) seeds its local updates."""
    run = config["run"]
    cid = index if client_id is None else client_id
    attack = attack_of(config)
    return ClientNode(cid, task.client_dataset(index), task.collate,
                      task.batch_size, model, partition, state, int(run["seed"]), lr=run["lr"], device=device,
                      coding=client_coding(config, partition, state), privacy=local_noise(config),
                      attack=attack if attack.hostile(cid) else None)


def attack_of(config: Mapping[str, Any]) -> Attack:
    """The run's simulated attack (core/attack.py); inactive without an [attack] table."""
    table = config.get("attack") or {}
    return parse_attack(table.get("kind"), table.get("attackers") or 1)


@dataclass(frozen=True)
class ClientData:
    """Where a client program's samples come from: `root` (the robot's own data: all its train scenes are its
    samples) or `shard` (i, n): the i-th of n partitions of the federation's task data (simulation on one machine,
    as `modfl train --transport filedrop` and Flower's simulation do)."""
    root: str | None = None
    shard: tuple[int, int] | None = None


def build_node(config: Mapping[str, Any], data: ClientData, device: str = "cpu",
               client_id: int | None = None) -> ClientNode:
    """A client program's node from the federation's config and its own data (what the robot holds)."""
    torch.manual_seed(int(config["run"]["seed"]))      # the same initial model as the server's (docs/filedrop.md)
    mspec, model = plugins.build_model(config["model"])
    model = model.to(device)
    tspec = plugins.load("tasks", config["task"]["name"])
    if data.root is not None:
        if "data_root" not in {p.name for p in tspec.params}:
            raise UserError(f"task {tspec.name} takes no data root; use --shard I/N")
        task, index = build_task(config, mspec, model, 1, data_root=data.root), 0
    elif data.shard is not None:
        index, n = data.shard
        task = build_task(config, mspec, model, n)
    else:
        raise UserError("say where this client's data is: --data ROOT (its own) or --shard I/N (a partition)")
    state = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
    return make_node(config, task, index, model, model.partition(), state, device, client_id=client_id)
