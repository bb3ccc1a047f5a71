"""PNG figures of runs and studies: velocity slice, convergence history, resolution ladder, REV,
fluidisation, Pareto front, stability heatmap.

Figures use matplotlib's object API with an Agg canvas (no pyplot, no global backend switch), so they
are safe in scripts, threads and notebooks; each file is written atomically.  numpy + matplotlib; no warp.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .atomic import _as_numpy, atomic_write_bytes

__all__ = ["plot_velocity_slice", "plot_convergence", "plot_resolution_ladder", "plot_rev", "plot_fluidization",
           "plot_pareto", "plot_heatmap"]


def _figure(figsize=(6.4, 4.8)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig, path, dpi=150) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


_LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "cm": 1e-2}


def plot_velocity_slice(
    path,
    speed,
    extent,
    circles: Iterable[tuple[float, float, float]] = (),
    title: str = "",
    *,
    length_unit: str = "mm",
    xlabel: str = "x",
    ylabel: str = "y",
    cbar_label: str = "|u| (m/s)",
    vmax: float | None = None,
    cmap: str = "viridis",
    dpi: int = 150,
) -> Path:
    """Velocity magnitude on a slice, with grain outlines, as a PNG.

    ``speed`` (nx, ny) m/s indexed [ix, iy] (NaN = solid, drawn grey); ``extent``
    (x0, x1, y0, y1) in m; ``circles`` [(cx, cy, r), ...] in m: the grains cut by the
    plane. Axes are shown in ``length_unit``.
    """
    from matplotlib.patches import Circle

    s = np.asarray(_as_numpy(speed), dtype=np.float64)
    if s.ndim != 2:
        raise ValueError(f"speed must be 2-D (nx, ny), got shape {s.shape}")
    k = 1.0 / _LENGTH_UNITS[length_unit]
    x0, x1, y0, y1 = (float(e) * k for e in extent)
    fig = _figure(figsize=(6.4, max(2.5, min(9.0, 5.4 * (y1 - y0) / max(x1 - x0, 1e-30) + 0.8))))
    ax = fig.add_subplot()
    from matplotlib import colormaps

    cm = colormaps[cmap].with_extremes(bad=(0.6, 0.6, 0.6))
    im = ax.imshow(np.ma.masked_invalid(s.T), origin="lower", extent=(x0, x1, y0, y1), cmap=cm, vmin=0.0,
                   vmax=vmax, interpolation="nearest", aspect="equal")
    for cx, cy, r in circles:
        ax.add_patch(Circle((cx * k, cy * k), r * k, fill=False, edgecolor="white", linewidth=0.8))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xlabel(f"{xlabel} ({length_unit})")
    ax.set_ylabel(f"{ylabel} ({length_unit})")
    if title:
        ax.set_title(title)
    fig.colorbar(im, ax=ax, label=cbar_label, shrink=0.9)
    return _save_png(fig, path, dpi)


def plot_convergence(path, steps, values, ylabel: str, *, title: str = "", xlabel: str = "fluid step",
                     logy: bool = False, reference: float | None = None, reference_label: str = "reference",
                     dpi: int = 150) -> Path:
    """A quantity (e.g. V_d or k) against the step, optionally with a reference line."""
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(np.asarray(steps), np.asarray(values, dtype=float), "-", color="C0", marker="." if len(steps) < 60 else None)
    if reference is not None:
        ax.axhline(reference, color="C3", linestyle="--", label=reference_label)
        ax.legend()
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)


def plot_resolution_ladder(path, cells, k, k_ext, band, p, *, title: str = "resolution ladder",
                           reference: float | None = None, reference_label: str = "reference",
                           dpi: int = 150) -> Path:
    """k of each level against N^−p (N cells per d50; a straight line in the asymptotic range), the
    Richardson-extrapolated k at N^−p = 0 with its GCI band."""
    n = np.asarray(cells, dtype=float)
    k = np.asarray(k, dtype=float)
    pp = float(p) if p is not None and np.isfinite(p) else 2.0
    x = n ** (-pp)
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(x, k, "o-", color="C0", label="levels")
    for xi, ki, ni in zip(x, k, n):
        ax.annotate(f"{int(ni)} cells/d", (xi, ki), textcoords="offset points", xytext=(4, 4), fontsize=8)
    if k_ext is not None and np.isfinite(k_ext):
        lo, hi = band
        ax.errorbar([0.0], [k_ext], yerr=[[k_ext - lo], [hi - k_ext]], fmt="s", color="C3", capsize=4,
                    label=f"extrapolated {k_ext:.4g} (GCI band)")
        ax.plot([0.0, x[-1]], [k_ext, k[-1]], ":", color="C3")
    if reference is not None:
        ax.axhline(reference, color="C2", linestyle="--", label=reference_label)
    ax.set_xlim(left=-0.05 * float(x.max()))
    ax.set_xlabel(f"N^-p (N cells per d50, p = {pp:.2f})")
    ax.set_ylabel("k (m/s)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)


def plot_rev(path, edges_m, k_values, k_mean, k_std, *, tolerance: float = 0.05,
             settling_edge: float | None = None, title: str = "representative volume", length_unit: str = "mm",
             dpi: int = 150) -> Path:
    """k against the sub-volume edge (a representative-volume study): every sub-volume's k (dots), each
    size's mean with its standard deviation as error bars, the ± ``tolerance`` band around the largest
    size's mean and the settling edge (a vertical line) if there is one; a log k axis where k spans more
    than a decade. ``k_values`` is a list (one a
    size) of lists of k (None: the sub-volume does not percolate, left out); means/stds None: none."""
    u = 1.0 / _LENGTH_UNITS[length_unit]
    e = np.asarray(edges_m, dtype=float) * u
    mean = np.array([np.nan if m is None else m for m in k_mean], dtype=float)
    std = np.array([0.0 if s is None else s for s in k_std], dtype=float)
    fig = _figure()
    ax = fig.add_subplot()
    xs, ys = [], []
    for ei, ks in zip(e, k_values):
        for k in ks:
            if k is not None and np.isfinite(k):
                xs.append(ei)
                ys.append(k)
    if xs:
        ax.plot(xs, ys, ".", color="C0", alpha=0.4, label="sub-volumes")
    ok = np.isfinite(mean)
    pos = np.asarray(ys + list(mean[ok]), dtype=float)
    logy = pos.size > 1 and np.all(pos > 0) and pos.max() > 10 * pos.min()  # k over a decade: log axis
    low = np.minimum(std, 0.9 * mean) if logy else std  # a log axis cannot show a bar through 0
    ax.errorbar(e[ok], mean[ok], yerr=[low[ok], std[ok]], fmt="o-", color="C0", capsize=4, label="mean ± std")
    if ok.any() and np.isfinite(mean[-1]):
        ref = mean[-1]
        ax.axhspan(ref * (1 - tolerance), ref * (1 + tolerance), color="C2", alpha=0.15,
                   label=f"largest size ± {100 * tolerance:g} %")
        ax.axhline(ref, color="C2", linestyle="--", linewidth=0.8)
    if settling_edge is not None:
        ax.axvline(settling_edge * u, color="C3", linestyle=":", label=f"settles at {settling_edge * u:.4g} {length_unit}")
    for ei, ks in zip(e, k_values):
        n_ok = sum(k is not None and np.isfinite(k) for k in ks)
        lbl = f"{len(ks)}" if n_ok == len(ks) else f"{n_ok}/{len(ks)}"
        ax.annotate(f"n={lbl}", (ei, 0), xycoords=("data", "axes fraction"), textcoords="offset points",
                    xytext=(0, 4), ha="center", fontsize=7)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(f"sub-volume edge ({length_unit})")
    ax.set_ylabel("k (m/s)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)


def plot_fluidization(path, gradients, pressure_drop, bed_height, i_c: float, *,
                      weight_pressure: float | None = None, title: str = "Upward seepage: heave",
                      dpi: int = 150) -> Path:
    """Pressure drop across the bed (Pa) and bed height (m) against the hydraulic gradient across the bed
    (the head lost over the bed's height, the gradient Terzaghi's i_c is written for).

    A vertical line marks Terzaghi's i_c; ``weight_pressure`` (Pa), the buoyant weight
    of the bed per area (G_s−1)(1−n)ρ_f g L, is drawn as a horizontal line if given.
    """
    i = np.asarray(gradients, dtype=float)
    fig = _figure(figsize=(6.4, 6.4))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(i, np.asarray(pressure_drop, dtype=float), "o-", color="C0", label="pressure drop across bed")
    if weight_pressure is not None:
        ax1.axhline(weight_pressure, color="C2", linestyle=":", label="buoyant weight of bed")
    ax2.plot(i, np.asarray(bed_height, dtype=float) * 1e3, "s-", color="C1", label="bed height")
    for ax in (ax1, ax2):
        ax.axvline(i_c, color="C3", linestyle="--", label=f"i_c = {i_c:.3g}")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    ax1.set_ylabel("ΔP (Pa)")
    ax2.set_ylabel("bed height (mm)")
    ax2.set_xlabel("hydraulic gradient across the bed i")
    if title:
        ax1.set_title(title)
    return _save_png(fig, path, dpi)


def _pareto_front(times, errors):
    order = np.argsort(times, kind="stable")
    front, best = [], np.inf
    for k in order:
        if errors[k] < best:
            front.append(k)
            best = errors[k]
    return front


def plot_pareto(path, times, errors, labels: Sequence[str], *, xlabel: str = "wall time (s)",
                ylabel: str = "relative error", title: str = "Speed vs accuracy", dpi: int = 150) -> Path:
    """Log–log cost/error scatter with a label at every point and the Pareto front drawn."""
    t = np.asarray(times, dtype=float)
    e = np.abs(np.asarray(errors, dtype=float))
    if not (len(t) == len(e) == len(labels)):
        raise ValueError("times, errors and labels must have the same length")
    ok = (t > 0) & (e > 0) & np.isfinite(t) & np.isfinite(e)
    fig = _figure(figsize=(7.0, 5.0))
    ax = fig.add_subplot()
    ax.scatter(t[ok], e[ok], color="C0", zorder=3)
    for k in np.flatnonzero(ok):
        ax.annotate(str(labels[k]), (t[k], e[k]), textcoords="offset points", xytext=(4, 4), fontsize="x-small")
    idx = np.flatnonzero(ok)
    if len(idx):
        front = idx[_pareto_front(t[idx], e[idx])]
        ax.plot(t[front], e[front], "--", color="C3", label="Pareto front", zorder=2)
        ax.legend()
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)


def plot_heatmap(path, x, y, classes, *, class_names: Sequence[str] | None = None, annotations=None,
                 xlabel: str = "", ylabel: str = "", title: str = "", colors: Sequence | None = None,
                 dpi: int = 150) -> Path:
    """A class map over two parameters, e.g. stable / unstable over (τ, cells per diameter).

    ``x`` (nx,) and ``y`` (ny,) are the tick values (numbers or strings); ``classes``
    (ny, nx) holds integer class indices into ``class_names``, or the class names
    themselves (strings; legend order = ``class_names`` or first appearance). Default
    colours run green, amber, red, blue, ...: list the good class first. ``annotations`` (ny, nx) optional text per cell (e.g. the error).
    """
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    c = np.asarray(classes)
    if c.ndim != 2 or c.shape != (len(y), len(x)):
        raise ValueError(f"classes must have shape (len(y), len(x)) = ({len(y)}, {len(x)}), got {c.shape}")
    if c.dtype.kind in "iub":
        idx = c.astype(int)
        names = list(class_names) if class_names is not None else [str(k) for k in range(int(idx.max()) + 1)]
    else:
        names = list(class_names) if class_names is not None else list(dict.fromkeys(str(v) for v in c.ravel()))
        lookup = {n: k for k, n in enumerate(names)}
        idx = np.vectorize(lambda v: lookup[str(v)])(c)
    ncls = max(len(names), int(idx.max()) + 1)
    default = ["#4daf4a", "#ffbf00", "#e41a1c", "#377eb8", "#984ea3", "#999999", "#a65628", "#f781bf"]
    cmap = ListedColormap(list(colors) if colors is not None else [default[k % len(default)] for k in range(ncls)])
    fig = _figure(figsize=(max(4.0, 0.8 * len(x) + 2.5), max(3.0, 0.6 * len(y) + 1.8)))
    ax = fig.add_subplot()
    ax.imshow(idx, origin="lower", cmap=cmap, vmin=-0.5, vmax=ncls - 0.5, aspect="auto", interpolation="nearest")
    ax.set_xticks(range(len(x)), [str(v) for v in x])
    ax.set_yticks(range(len(y)), [str(v) for v in y])
    if annotations is not None:
        ann = np.asarray(annotations, dtype=object)
        for r in range(ann.shape[0]):
            for q in range(ann.shape[1]):
                if ann[r, q] is not None and str(ann[r, q]) != "":
                    ax.text(q, r, str(ann[r, q]), ha="center", va="center", fontsize="x-small")
    ax.legend(handles=[Patch(color=cmap(k), label=names[k]) for k in range(len(names))],
              loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    return _save_png(fig, path, dpi)
