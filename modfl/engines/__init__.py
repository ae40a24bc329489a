"""Adapters that run a modfl federation on an existing distributed engine (Flower: `modfl/engines/flower/`)."""
