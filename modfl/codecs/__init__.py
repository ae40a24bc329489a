"""modfl's built-in update codecs (registered in pyproject.toml's `modfl.codecs` entry points, like a third party's):
`none`, `fp16`, `bf16`, `int8` (blockwise absmax, deterministic or stochastic rounding) and `topk` (a fraction of each
module's entries by magnitude, with error feedback). The contract is `modfl.core.codec.Codec` (docs/plugins.md)."""
