"""modfl-normselect: the `normselect` strategy plugin (see strategy.py for the method)."""

from modfl_normselect.strategy import PLUGIN, NormSelect, module_update_norms

__all__ = ["PLUGIN", "NormSelect", "module_update_norms"]
__version__ = "0.1.0"
