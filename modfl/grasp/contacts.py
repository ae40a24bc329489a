"""The jaw contacts both force-closure backends return (the SDF march in `sdf`, mesh raycasts in `forceclosure`).

A module of its own so that `forceclosure` can import `sdf` and `sdf` can name its result type without importing
`forceclosure` back: the dependency runs one way, forceclosure → sdf → contacts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Contacts:
    """Jaw contacts of G grasps; rows where ``found`` is False hold NaN."""

    found: np.ndarray  # (G,) bool, both jaws hit the surface within the opening width
    points: np.ndarray  # (G, 2, 3) contact points
    normals: np.ndarray  # (G, 2, 3) unit surface normals at the contacts (sign irrelevant)
