"""Built-in strategies, each registered as a plugin through modfl's own entry points."""
