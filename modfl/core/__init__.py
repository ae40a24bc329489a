"""Domain-agnostic FL machinery. Imports torch, numpy and safetensors only (never strategies, models or transports)."""
