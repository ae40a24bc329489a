"""modfl's built-in aggregation rules (registered in pyproject.toml's `modfl.aggregators` entry points, like a third
party's): `mean` (the default streaming mean), `clip` (norm clipping in front of the mean), `median`, `trimmed` and
`krum`. The contract is `modfl.core.aggregator.Aggregator` (docs/plugins.md, "Aggregators"; the math in
docs/architecture.md, "Robust aggregation")."""
