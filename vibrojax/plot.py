"""Figures of box collections and box measures: projections onto two or three coordinates.

A box collection at depth ``d`` projects onto the cells of the grid in the kept
coordinates (the boxes' multi-indices restricted to those dimensions). A box measure
projects by summing the weights of all boxes over the projected-away coordinates; the
plotted density is that mass per unit area (volume) of the projected cell.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm

from vibrojax.boxes import BoxSet

__all__ = [
    "basin_figure",
    "drill_covering_figures",
    "fig8",
    "fig9",
    "project",
    "projection_2d",
    "projection_3d",
]

#: Drill coordinates (phi, x, xdot, ydot) of the seed's figures.
PHI, X, XDOT, YDOT = 0, 1, 2, 3


def project(
    boxes: BoxSet, dims: Sequence[int], weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Projection of ``boxes`` onto the coordinates ``dims``.

    Returns ``(cells, mass, centres)``: the unique projected cell multi-indices ``(M,
    len(dims))``, per cell the summed ``weights`` (default: the number of boxes), and
    the cell centres in the kept coordinates.
    """
    dims = [int(d) for d in dims]
    n = boxes.grid.ndim
    if len(set(dims)) != len(dims) or any(not 0 <= d < n for d in dims):
        raise ValueError(f"dims must be distinct coordinates in [0, {n}), got {dims}")
    idx = boxes.grid.unravel(boxes.keys, boxes.depth)[:, dims]
    w = np.ones(len(boxes)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(boxes),):
        raise ValueError(f"weights have shape {w.shape}, expected ({len(boxes)},)")
    cells, inv = np.unique(idx, axis=0, return_inverse=True)
    mass = np.bincount(inv.ravel(), weights=w, minlength=len(cells))
    width = boxes.grid.width(boxes.depth)[dims]
    centres = boxes.grid.lower[dims] + (cells + 0.5) * width
    return cells, mass, centres


def _grid_image(boxes: BoxSet, dims: Sequence[int], values: np.ndarray, cells: np.ndarray):
    ncell = boxes.grid.cells(boxes.depth)[list(dims)]
    img = np.full((ncell[1], ncell[0]), np.nan)
    img[cells[:, 1], cells[:, 0]] = values
    lo = boxes.grid.lower[list(dims)]
    hi = boxes.grid.upper[list(dims)]
    return img, (lo[0], hi[0], lo[1], hi[1])


def projection_2d(
    boxes: BoxSet,
    dims: tuple[int, int],
    *,
    weights: np.ndarray | None = None,
    labels: Sequence[str] | None = None,
    title: str = "",
    ax: plt.Axes | None = None,
    cmap: str = "viridis",
    log: bool = True,
    colorbar_label: str = "",
):
    """Draw the projection of ``boxes`` (``weights`` None: the covering, filled cells;
    else the density of the projected measure, mass per cell area) on ``dims`` =
    (horizontal, vertical). Returns the axes."""
    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 5.2))
    cells, mass, _ = project(boxes, dims, weights)
    w = boxes.grid.width(boxes.depth)[list(dims)]
    if weights is None:
        img, ext = _grid_image(boxes, dims, np.ones(len(cells)), cells)
        ax.imshow(img, origin="lower", extent=ext, aspect="auto", cmap="Greys", vmin=0, vmax=1.6,
                  interpolation="nearest")
    else:
        dens = mass / (w[0] * w[1])
        pos = dens > 0
        img, ext = _grid_image(boxes, dims, np.where(pos, dens, np.nan), cells)
        norm = LogNorm(vmin=max(dens[pos].max() * 1e-6, dens[pos].min()), vmax=dens[pos].max()) \
            if log and pos.any() else None
        im = ax.imshow(img, origin="lower", extent=ext, aspect="auto", cmap=cmap, norm=norm,
                       interpolation="nearest")
        ax.figure.colorbar(im, ax=ax, label=colorbar_label)
    if labels is not None:
        ax.set_xlabel(labels[dims[0]])
        ax.set_ylabel(labels[dims[1]])
    ax.set_title(title)
    return ax


def projection_3d(
    boxes: BoxSet,
    dims: tuple[int, int, int],
    *,
    weights: np.ndarray | None = None,
    labels: Sequence[str] | None = None,
    title: str = "",
    fig: plt.Figure | None = None,
    max_points: int = 60_000,
    cmap: str = "viridis",
    colorbar_label: str = "",
):
    """3-D scatter of the projected cell centres of ``boxes`` on ``dims``, coloured by the
    number of boxes projecting onto each cell, or by the projected measure's log10
    density when ``weights`` are given (at most ``max_points`` cells, the heaviest kept
    when thinning). Returns the 3-D axes."""
    if fig is None:
        fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    _, mass, c = project(boxes, dims, weights)
    if len(c) > max_points:
        keep = np.argsort(mass)[-max_points:] if weights is not None else \
            np.random.default_rng(0).choice(len(c), max_points, replace=False)
        c, mass = c[keep], mass[keep]
    size = float(np.clip(3e4 / max(len(c), 1), 1.5, 40.0))
    if weights is None:  # colour: how many boxes project onto the cell
        order = np.argsort(mass)
        sc = ax.scatter(*(c[order].T), s=size, c=mass[order], cmap="cividis_r", alpha=0.45,
                        depthshade=False, linewidths=0)
        fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.1,
                     label=colorbar_label or "boxes projecting onto the cell")
    else:
        vol = np.prod(boxes.grid.width(boxes.depth)[list(dims)])
        dens = mass / vol
        pos = dens > 0
        order = np.argsort(dens[pos])
        sc = ax.scatter(*(c[pos][order].T), s=size, c=np.log10(dens[pos][order]), cmap=cmap,
                        alpha=0.5, depthshade=False, linewidths=0)
        fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.1, label=colorbar_label)
    if labels is not None:
        ax.set_xlabel(labels[dims[0]])
        ax.set_ylabel(labels[dims[1]])
        ax.set_zlabel(labels[dims[2]])
    ax.set_title(title)
    return ax


# ----------------------------------------------------------------- the drill's figures


def _drill_labels():
    from vibrojax.drill_analysis import LABELS

    return LABELS


def fig8(boxes: BoxSet, model, path: str | Path, *, weights: np.ndarray | None = None,
         title: str = "", colorbar_label: str = "") -> Path:
    """Seed Fig. 8: the covering (or a measure's density) projected on the ẏ–ẋ plane, with
    the line ẏ = ẋ (the seed's) and the band ẏ = ẋ ± u0Ω that the exact constraint
    ẏ ≤ ẋ + u0Ω sin φ projects to (no state lies to the lower right of its upper edge)."""
    fig, ax = plt.subplots(figsize=(6.8, 5.4))
    projection_2d(boxes, (YDOT, XDOT), weights=weights, labels=_drill_labels(), ax=ax,
                  title=title, colorbar_label=colorbar_label)
    lo, hi = boxes.grid.lower, boxes.grid.upper
    v = np.array([max(lo[YDOT], lo[XDOT] - 1), min(hi[YDOT], hi[XDOT] + 1)])
    w = float(model.u0) * float(model.omega)
    ax.plot(v, v, "r-", lw=1.2, label="ẏ = ẋ")
    ax.plot(v, v - w, "r--", lw=0.8, label="ẏ = ẋ ± u0Ω")
    ax.plot(v, v + w, "r--", lw=0.8)
    ax.set_xlim(lo[YDOT], hi[YDOT])
    ax.set_ylim(lo[XDOT], hi[XDOT])
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def fig9(boxes: BoxSet, path: str | Path, *, weights: np.ndarray | None = None,
         title: str = "", colorbar_label: str = "") -> Path:
    """Seed Fig. 9: projected cells in ẏ–x–ẋ space (box centres of the projected cells), with
    the tilted plane ẏ = ẋ."""
    fig = plt.figure(figsize=(7.8, 6.6))
    ax = projection_3d(boxes, (YDOT, X, XDOT), weights=weights, labels=_drill_labels(),
                       fig=fig, title=title, colorbar_label=colorbar_label)
    lo, hi = boxes.grid.lower, boxes.grid.upper
    yd = np.linspace(max(lo[YDOT], lo[XDOT]), min(hi[YDOT], hi[XDOT]), 2)
    xx = np.linspace(lo[X], hi[X], 2)
    Y, XX = np.meshgrid(yd, xx)
    ax.plot_surface(Y, XX, Y, color="tab:red", alpha=0.18, linewidth=0)
    ax.set_xlim(lo[YDOT], hi[YDOT])
    ax.set_ylim(lo[X], hi[X])
    ax.set_zlim(lo[XDOT], hi[XDOT])
    ax.view_init(elev=22, azim=-58)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def drill_covering_figures(boxes: BoxSet, model, stem: str | Path, *, title: str = "",
                           weights: np.ndarray | None = None, what: str = "covering",
                           colorbar_label: str = "") -> list[Path]:
    """Write ``<stem>_fig8.png`` and ``<stem>_fig9.png`` (see :func:`fig8`, :func:`fig9`)."""
    stem = Path(stem)
    head = f"{what}: " if what else ""
    label8 = label9 = colorbar_label
    if weights is not None and not colorbar_label:
        label8 = "density: mass per unit area, 1/(m/s)²"
        label9 = "log10 density: mass per unit volume, 1/((m/s)² m)"
    return [
        fig8(boxes, model, stem.with_name(stem.name + "_fig8.png"), weights=weights,
             title=f"{head}projection on ẏ–ẋ\n{title}", colorbar_label=label8),
        fig9(boxes, stem.with_name(stem.name + "_fig9.png"), weights=weights,
             title=f"{head}projection into ẏ–x–ẋ\n{title}", colorbar_label=label9),
    ]


def basin_figure(boxes: BoxSet, prob: np.ndarray, fractions: np.ndarray,
                 dims: tuple[int, int], labels, path: str | Path, top: int = 6) -> Path:
    """Basins projected on ``dims``: each projected cell coloured by the attractor that
    collects most of its boxes' probability (the ``top`` attractors by basin fraction get
    their own colour, the rest share one), shaded by that attractor's share of the
    cell's mass; grey where the mass escapes."""
    from matplotlib.colors import ListedColormap

    fig, ax = plt.subplots(figsize=(8.6, 5.4))
    n_att = prob.shape[1]
    order = np.argsort(-np.asarray(fractions))[:top] if n_att else np.zeros(0, int)
    groups = np.zeros((len(boxes), len(order) + 2))
    for g, a in enumerate(order):
        groups[:, g] = prob[:, a]
    rest = [a for a in range(n_att) if a not in set(order.tolist())]
    groups[:, len(order)] = prob[:, rest].sum(axis=1) if rest else 0.0
    groups[:, -1] = 1.0 - prob.sum(axis=1) if n_att else 1.0
    idx = boxes.grid.unravel(boxes.keys, boxes.depth)[:, list(dims)]
    cells, inv = np.unique(idx, axis=0, return_inverse=True)
    mass = np.zeros((len(cells), groups.shape[1]))
    np.add.at(mass, inv.ravel(), groups)
    win = mass.argmax(axis=1)
    share = mass.max(axis=1) / np.maximum(mass.sum(axis=1), 1e-300)
    ncell = boxes.grid.cells(boxes.depth)[list(dims)]
    img = np.full((ncell[1], ncell[0]), np.nan)
    img[cells[:, 1], cells[:, 0]] = win
    alpha = np.zeros((ncell[1], ncell[0]))
    alpha[cells[:, 1], cells[:, 0]] = 0.35 + 0.65 * share
    base = plt.get_cmap("tab10")
    colours = [base(i) for i in range(len(order))] + [(0.55, 0.35, 0.2, 1.0), (0.7, 0.7, 0.7, 1.0)]
    cmap = ListedColormap(colours)
    lo, hi = boxes.grid.lower[list(dims)], boxes.grid.upper[list(dims)]
    ax.imshow(img, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), aspect="auto",
              cmap=cmap, vmin=-0.5, vmax=len(colours) - 0.5, alpha=alpha,
              interpolation="nearest")
    from matplotlib.patches import Patch

    handles = [Patch(color=colours[g], label=f"attractor {a}: {fractions[a]:.3g}")
               for g, a in enumerate(order)]
    if rest:
        handles.append(Patch(color=colours[-2], label=f"{len(rest)} others: "
                                                     f"{np.sum(np.asarray(fractions)[rest]):.3g}"))
    handles.append(Patch(color=colours[-1], label="escapes"))
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              title="basin fraction", title_fontsize=7)
    ax.set_xlabel(labels[dims[0]])
    ax.set_ylabel(labels[dims[1]])
    ax.set_title(f"basins, depth {boxes.depth}, {len(boxes)} boxes, {n_att} attractors")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
