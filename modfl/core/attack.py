"""Simulated hostile clients, for measuring what the aggregation rules withstand (docs/architecture.md, "Robust
aggregation"; issue 26's "AP of each rule with 0 and 1 attacker").

An attacker is an enrolled client that trains honestly and then sends a well-formed, finite but poisoned update: the
case the file drop's authentication cannot catch (docs/filedrop.md, security model). `[attack] kind` says what it
sends in place of its update u (after its own clipping and local noise, before its codec, as a real client would
craft the message it signs):

  scale:F       F u           (a scaled update: F = 1e6 takes the mean wherever it likes)
  signflip[:F]  -F u          (F = 1: the update turned around)

(a phase that uploads values — FedLAMA's syncs — gets base + F u, u the change since the client's model before it
trained, so the attack is the same whatever the strategy uploads).

`attackers = N`: clients 0..N-1 attack (the partitions are IID or seeded, so which ids does not matter). This is an
experiment knob of the in-memory engine only: a deployment's robots never read it (session.check_config refuses it
with another transport), and a run with an attack says so in its summary and identity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import torch

from modfl.errors import ConfigError

KINDS = ("none", "scale", "signflip")


@dataclass(frozen=True)
class Attack:
    kind: str = "none"
    factor: float = 1.0
    attackers: int = 1

    @property
    def active(self) -> bool:
        return self.kind != "none"

    def spec(self) -> str:
        if not self.active:
            return "none"
        return f"{self.kind}:{self.factor:g}"

    def hostile(self, client_id: int) -> bool:
        return self.active and 0 <= client_id < self.attackers

    def apply(self, update: Mapping[str, torch.Tensor],
              base: Mapping[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """What the attacker sends instead of `update` (integer tensors, which are not averaged, unchanged). `base`:
        the phase uploads values, not changes (FedLAMA's syncs), so the change since `base` (the client's model
        before it trained) is what gets scaled: it sends base + f (values - base)."""
        f = self.factor if self.kind == "scale" else -self.factor
        if base is None:
            return {k: v * f if v.is_floating_point() else v for k, v in update.items()}
        return {k: base[k] + f * (v - base[k]) if v.is_floating_point() else v for k, v in update.items()}


def parse_attack(kind: str | None, attackers: int = 1, where: str = "--attack") -> Attack:
    """`none`, `scale:F`, `signflip` or `signflip:F`; a bad one is a one-line ConfigError naming the forms."""
    text = (kind or "none").strip()
    name, _, arg = text.partition(":")
    if name not in KINDS:
        raise ConfigError(f"{where} {text!r}: unknown attack; known: none, scale:F (e.g. scale:1e6), signflip[:F]")
    if name == "none":
        if arg:
            raise ConfigError(f"{where} none takes no argument")
        return Attack()
    if name == "scale" and not arg:
        raise ConfigError(f"{where} scale needs its factor, e.g. {where} scale:1e6")
    try:
        factor = float(arg) if arg else 1.0
    except ValueError:
        raise ConfigError(f"{where} {text!r}: the factor must be a number, e.g. {name}:1e6") from None
    if not math.isfinite(factor) or factor <= 0:
        raise ConfigError(f"{where} {text!r}: the factor must be finite and > 0 (signflip already turns the sign)")
    return Attack(name, factor, int(attackers))
