"""A picture of a prior bundle: three orthographic views of the tree (branch names, anchors) and a
grid of anchor depth maps. matplotlib with the Agg backend (no display needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import GablError
from ..fileio import atomic_path
from .bundle import PriorBundle

VIEWS = (("x", "y", 0, 1), ("x", "z", 0, 2), ("y", "z", 1, 2))  # (h label, v label, h axis, v axis)
MAX_DEPTHS = 256   # 32 rows of depth maps: a figure 70 inches tall already
FORMATS = ("png", "jpg", "jpeg", "pdf", "svg", "tif", "tiff", "webp")   # matplotlib's Agg writes each


def figure_format(out: str | Path) -> str:
    """The image format `out`'s suffix names ('png' for x.png), or GablError: the file is written in that
    format, never PNG data under another name."""
    fmt = Path(out).suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise GablError(f"--out {out}: '{Path(out).suffix or '(no suffix)'}' is not an image format this writes",
                        f"name the file .png (or {', '.join('.' + f for f in FORMATS[1:])})")
    return fmt


def check_num_depths(num_depths: int) -> None:
    if not 1 <= num_depths <= MAX_DEPTHS:
        raise GablError(f"--depths {num_depths} is out of range", f"show 1 to {MAX_DEPTHS} anchor depth maps")


def save_figure(bundle: PriorBundle, out: str | Path, num_depths: int = 32, cols: int = 8,
                overwrite: bool = True) -> Path:
    """Draw `bundle` to `out`, in the format its suffix names (.png, .jpg, .pdf, .svg, ...). The anchors
    whose depth maps are shown are numbered in the views."""
    check_num_depths(num_depths)
    fmt = figure_format(out)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.colors import PowerNorm

    tree = bundle.tree
    K = bundle.num_anchors
    shown = np.unique(np.linspace(0, K - 1, min(num_depths, K)).round().astype(int))
    rows = int(np.ceil(len(shown) / cols))
    fig = plt.figure(figsize=(16, 5.5 + 2.1 * rows))
    outer = fig.add_gridspec(2, 1, height_ratios=[5.5, 2.1 * rows], hspace=0.15)
    top = outer[0].subgridspec(1, 3, wspace=0.25)
    grid = outer[1].subgridspec(rows, cols, hspace=0.35, wspace=0.1)
    gen = np.array([tree.branches[b].generation if 0 <= b < len(tree.branches) else 0 for b in tree.node_branch])
    seg = tree.points[tree.edges]  # [E, 2, 3]
    cmap = plt.get_cmap("viridis", max(gen.max() + 1, 2))
    lo, hi = tree.points.min(0), tree.points.max(0)
    mid, half = (lo + hi) / 2, 0.55 * (hi - lo).max() + 1.0  # one square box for all views: same scale
    for v, (hl, vl, h, w) in enumerate(VIEWS):
        ax = fig.add_subplot(top[0, v])
        ax.add_collection(LineCollection(seg[:, :, [h, w]], colors=cmap(gen[tree.edges[:, 1]]), linewidths=1.2))
        a = bundle.anchor_positions
        ax.scatter(a[:, h], a[:, w], s=5, c="tab:red", zorder=3, label=f"{K} anchors")
        for k in shown:
            ax.annotate(str(k), a[k, [h, w]], fontsize=6, color="tab:red", xytext=(2, 2), textcoords="offset points")
        ax.scatter(*tree.points[tree.root, [h, w]], s=40, marker="*", c="k", zorder=4, label="trachea root")
        for b in tree.branches:
            if b.name and b.nodes:
                p = tree.points[b.nodes[len(b.nodes) // 2]]
                ax.annotate(b.name, p[[h, w]], fontsize=7, ha="center",
                            bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.7))
        ax.set_xlim(mid[h] - half, mid[h] + half)
        ax.set_ylim(mid[w] - half, mid[w] + half)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{hl} (mm)")
        ax.set_ylabel(f"{vl} (mm)")
        ax.set_title(f"{hl}-{vl} view")
        if v == 0:
            ax.legend(loc="best", fontsize=7)
    d = bundle.anchor_depths
    vmax = float(np.percentile(d[d > 0], 99)) if np.any(d > 0) else 1.0
    for j, k in enumerate(shown):
        ax = fig.add_subplot(grid[j // cols, j % cols])
        im = ax.imshow(np.where(d[k] > 0, d[k], np.nan), cmap="magma_r", norm=PowerNorm(0.5, 0, vmax))
        name = tree.branches[tree.node_branch[bundle.anchor_node[k]]].name if tree.branches else ""
        ax.set_title(f"#{k} {name}"[:28], fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=fig.axes[3:], shrink=0.6, label="depth (mm), 0 / white: nothing hit")
    src = bundle.source.get("name") or "airway"
    h, w = d.shape[1:]
    fig.suptitle(f"prior bundle of {src}: {len(tree.points)} centerline nodes, {len(tree.tips())} tips, "
                 f"{tree.max_generation()} generations, {K} anchors, depth {w}x{h}")
    out = Path(out)
    with atomic_path(out, overwrite=overwrite) as tmp:
        fig.savefig(tmp, dpi=110, format=fmt)
    plt.close(fig)
    return out
