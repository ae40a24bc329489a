"""Privacy accounting for `--dp` runs (docs/architecture.md, "Differential privacy"): the accountant the assembly
hands the federation (core stays free of it; core/privacy.py holds the mechanism)."""
