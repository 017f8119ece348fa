"""The canonical airway frame (docs/architecture.md): origin at the carina, +z along the trachea
pointing distally, +x towards the right main bronchus (orthogonalised against z), y = z x x."""
from __future__ import annotations

import numpy as np

from ..errors import AirwayError
from ..geometry import make_pose
from .tree import CenterlineTree


def canonical_from_ct(tree: CenterlineTree) -> np.ndarray:
    """-> [4, 4] rigid transform taking CT-frame points (mm) to the canonical airway frame.

    The carina is the trachea branch's last node; the tracheal axis runs from the root to it; the
    right main bronchus direction is from the carina to the bronchus' last node (its bifurcation).
    """
    by_name = {b.name: b for b in tree.branches if b.name}
    if "trachea" not in by_name or "right main bronchus" not in by_name:
        raise AirwayError("the centerline has no named trachea and right main bronchus (no bifurcation "
                          "below the trachea was found)", "check the airway: it must include the carina "
                          "and both main bronchi")
    carina = tree.points[by_name["trachea"].nodes[-1]]
    z = carina - tree.points[tree.root]
    right = tree.points[by_name["right main bronchus"].nodes[-1]] - carina
    x = right - (right @ z) / max(z @ z, 1e-12) * z
    if np.linalg.norm(z) < 1e-6 or np.linalg.norm(x) < 1e-6:
        raise AirwayError("the trachea or right main bronchus has no direction (degenerate centerline)",
                          "check the airway mesh")
    z, x = z / np.linalg.norm(z), x / np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])  # rows: canonical axes in CT coordinates
    return make_pose(R, -R @ carina)
