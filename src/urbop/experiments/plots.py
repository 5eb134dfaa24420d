"""Sweep plots, read at a glance: x and y against time per value (the UR3e paper's Figs. 6-8),
the ball's paths on the plate (its Fig. 9), and a heat map of settling time over two
parameters with unstable, limit-cycle and fell-off points marked. Millimetres and the
parameter's own unit (the paper's for PID gains given in it) at the edges; legends outside.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from urbop.experiments.sweep import Param, SweepPlan, Trial


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _fmt(p: Param, v: float) -> str:
    return f"{p.shown(v):.3g}"


def _label(p: Param) -> str:
    return f"{p.name} ({'paper unit' if p.paper else p.key.split('.', 1)[1]})"


def one_param_trials(plan: SweepPlan, which: int, start_index: int = 0, seed: int = 0) -> list[Trial]:
    """Trials along parameter ``which`` with the others at their middle grid value, from one
    start and seed (in grid order)."""
    mids = [p.values_si[len(p.values_si) // 2] for p in plan.params]
    out = []
    for t in plan.trials:
        if plan.case_index(t) != start_index or t.seed != seed:
            continue
        if all(j == which or math.isclose(t.values[j], mids[j]) for j in range(len(plan.params))):
            out.append(t)
    return sorted(out, key=lambda t: t.values[which])


def plot_time(path: Path, plan: SweepPlan, traces: dict[int, np.ndarray], which: int, title: str,
              start_index: int = 0) -> bool:
    """x and y (mm) against time, one trace per value of parameter ``which``."""
    plt = _plt()
    p = plan.params[which]
    trials = [t for t in one_param_trials(plan, which, start_index) if len(traces.get(t.index, ()))]
    if not trials:
        return False
    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True, constrained_layout=True)
    cmap = plt.get_cmap("viridis")
    for k, t in enumerate(trials):
        tr = traces[t.index]
        c = cmap(k / max(1, len(trials) - 1))
        axes[0].plot(tr[:, 0], tr[:, 1] * 1e3, color=c, lw=1.1, label=_fmt(p, t.values[which]))
        axes[1].plot(tr[:, 0], tr[:, 2] * 1e3, color=c, lw=1.1)
    hx, hy = plan.plate_half_mm
    for ax, lim, name in ((axes[0], hx, "x"), (axes[1], hy, "y")):
        ax.axhspan(-10, 10, color="tab:green", alpha=0.12, lw=0)
        ax.axhline(lim, color="k", lw=0.6, ls=":")
        ax.axhline(-lim, color="k", lw=0.6, ls=":")
        ax.set_ylim(-lim * 1.1, lim * 1.1)
        ax.set_ylabel(f"ball {name} (mm)")
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("time (s)")
    axes[1].set_xlim(0, plan.duration_s)
    axes[0].set_title(f"{title}\n{plan.case_label(start_index)}, seed 0; green: 1 cm band, dotted: plate edge",
                      fontsize=10)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right upper", title=_label(p),
               fontsize=8, title_fontsize=8, ncol=1 if len(trials) <= 20 else 2)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def plot_paths(path: Path, plan: SweepPlan, traces: dict[int, np.ndarray], which: int, title: str) -> bool:
    """The ball's path on the plate per value (Fig. 9), from every start, seed 0."""
    plt = _plt()
    p = plan.params[which]
    per_start = [[t for t in one_param_trials(plan, which, k) if len(traces.get(t.index, ()))]
                 for k in range(len(plan.starts_mm))]
    if not any(per_start):
        return False
    values = sorted({t.values[which] for ts in per_start for t in ts})
    cmap = plt.get_cmap("viridis")
    fig, ax = plt.subplots(figsize=(10, 6.5), constrained_layout=True)
    hx, hy = plan.plate_half_mm
    ax.add_patch(plt.Rectangle((-hx, -hy), 2 * hx, 2 * hy, fill=False, color="k", lw=1))
    ax.add_patch(plt.Circle((0, 0), 10, fill=False, color="tab:green", lw=1, ls="--"))
    seen = set()
    for ts in per_start:
        for t in ts:
            tr = traces[t.index]
            k = values.index(t.values[which])
            lab = _fmt(p, t.values[which]) if k not in seen else None
            seen.add(k)
            ax.plot(tr[:, 1] * 1e3, tr[:, 2] * 1e3, color=cmap(k / max(1, len(values) - 1)), lw=0.9, label=lab)
            ax.plot(tr[0, 1] * 1e3, tr[0, 2] * 1e3, "o", color="k", ms=3)
    ax.set_aspect("equal")
    ax.set_xlim(-hx * 1.15, hx * 1.15)
    ax.set_ylim(-hy * 1.15, hy * 1.15)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"{title}\nball paths (dots: releases; dashed: 1 cm around the set-point)", fontsize=10)
    handles, labels = ax.get_legend_handles_labels()
    order = np.argsort([float(v) for v in labels])
    fig.legend([handles[i] for i in order], [labels[i] for i in order], loc="outside right upper",
               title=_label(p), fontsize=8, title_fontsize=8)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


MARKERS = {"fell_off": ("v", "tab:red", "fell off (majority)"), "unstable": ("x", "tab:red", "unstable (growing)"),
           "limit_cycle": ("o", "tab:orange", "limit cycle"), "slow": (".", "0.3", "not settled: slow or offset")}


def plot_heatmap(path: Path, plan: SweepPlan, summary: Sequence[dict], i: int = 0, j: int = 1) -> bool:
    """Median settling time to 1 cm over parameters ``i`` (x axis) and ``j`` (y axis); grey
    where not every trial settled, marked by the cell's majority outcome."""
    if len(plan.params) < 2:
        return False
    plt = _plt()
    pi, pj = plan.params[i], plan.params[j]
    xs, ys = sorted(set(pi.values_si)), sorted(set(pj.values_si))
    grid = np.full((len(ys), len(xs)), np.nan)
    marks: dict[str, list[tuple[int, int]]] = {k: [] for k in MARKERS}
    others = [k for k in range(len(plan.params)) if k not in (i, j)]
    mids = {k: plan.params[k].values_si[len(plan.params[k].values_si) // 2] for k in others}
    for row in summary:
        if any(not math.isclose(row[plan.params[k].key], mids[k]) for k in others):
            continue
        a = xs.index(min(xs, key=lambda v: abs(v - row[pi.key])))
        b = ys.index(min(ys, key=lambda v: abs(v - row[pj.key])))
        if row["settling_time_1cm_median_s"] is not None:
            grid[b, a] = row["settling_time_1cm_median_s"]
        if row["outcome"] in marks:
            marks[row["outcome"]].append((a, b))
    fig, ax = plt.subplots(figsize=(9.5, 6.5), constrained_layout=True)
    cmap = plt.get_cmap("viridis_r").copy()
    cmap.set_bad("0.85")
    im = ax.imshow(grid, origin="lower", cmap=cmap, aspect="auto", vmin=0, vmax=plan.duration_s)
    for k, pts in marks.items():
        if pts:
            m, c, lab = MARKERS[k]
            ax.scatter([p[0] for p in pts], [p[1] for p in pts], marker=m, color=c, s=40, label=lab)
    ax.set_xticks(range(len(xs)), [_fmt(pi, v) for v in xs], rotation=45, fontsize=8)
    ax.set_yticks(range(len(ys)), [_fmt(pj, v) for v in ys], fontsize=8)
    ax.set_xlabel(_label(pi))
    ax.set_ylabel(_label(pj))
    n_runs = len(plan.starts_mm) * len(plan.seeds)
    ax.set_title(f"median settling time to 1 cm over {n_runs} runs per cell "
                 f"({len(plan.starts_mm)} {plan.case_noun} x {len(plan.seeds)} seeds);\ngrey: not all runs settled "
                 f"(in the band for the whole last {plan.steady_window_s:g} s)", fontsize=10)
    fig.colorbar(im, ax=ax, label="settling time (s)")
    if any(marks.values()):
        fig.legend(loc="outside lower center", ncol=4, fontsize=8)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True
