"""Helpers to assemble small federations on the toy model for tests."""

from modfl.session import Assembled, resolve_config


def toy_federation(strategy="fedavg", clients=4, rounds=3, run_dir=None, seed=0, extra=None, **run):
    flags = {"strategy": strategy, "model": "toy", "clients": clients, "rounds": rounds, "seed": seed,
             "eval_every": run.pop("eval_every", 0), **run}
    extra = dict(extra or {})
    extra.setdefault("samples_per_client", 24)
    cfg = resolve_config(flags, extra, None)
    return Assembled(cfg, run_dir)
