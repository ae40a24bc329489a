"""modfl on Flower (flwr 1.42, Message API): a modfl Transport whose messages travel through a Flower Grid.

Importing this package does not import flwr, so `modfl plugins` lists the `flower` transport without the extra; the
modules that need flwr (`wire`, `server`, `client_app`, `server_app`, `simulation`) call `require_flower()` first, which
turns a missing extra into one line saying how to install it. docs/flower.md describes the design and the deployment.
"""

from __future__ import annotations

import importlib.util

from modfl.errors import UserError

INSTALL_HINT = "pip install 'modfl[flower]' (bin/bootstrap installs it unless MODFL_NO_FLOWER=1)"


def require_flower(simulation: bool = False) -> None:
    """Raise a one-line UserError unless flwr (and, for the simulation engine, ray) can be imported."""
    missing = [m for m in (("flwr", "ray") if simulation else ("flwr",)) if importlib.util.find_spec(m) is None]
    if missing:
        raise UserError(f"the flower transport needs {' and '.join(missing)}, which are not installed: {INSTALL_HINT}")
