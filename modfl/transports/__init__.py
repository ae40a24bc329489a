"""Built-in transports: `memory` (in-process)."""
