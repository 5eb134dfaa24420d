"""The replay's comparison plot (PNG, matplotlib's Agg backend): recorded against recomputed
plate position and commanded tilt over time, with the frames that differ marked."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


PLATE_AND_COMMANDS = (("x_m", "plate x", 1e3, "mm"), ("y_m", "plate y", 1e3, "mm"),
                      ("cmd_tilt_x_rad", "tilt_x command", float(np.degrees(1.0)), "deg"),
                      ("cmd_tilt_y_rad", "tilt_y command", float(np.degrees(1.0)), "deg"))


def compare_plot(path: str | Path, rows: Sequence[dict[str, Any]], *, title: str = "",
                 notes: Sequence[str] = (),
                 fields: Sequence[tuple[str, str, float, str]] = PLATE_AND_COMMANDS) -> None:
    """``rows`` are compare.csv rows (``rec_*``/``new_*`` per compared field, ``same``);
    ``fields``: the four panels, (field, label, scale, unit)."""
    t = np.array([r["t_s"] for r in rows], dtype=np.float64)

    def col(name: str, scale: float = 1.0) -> np.ndarray:
        return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows], dtype=np.float64) * scale

    differs = np.array([not r["same"] for r in rows], dtype=bool)
    fig, axes = plt.subplots(len(fields), 1, figsize=(11, 9), sharex=True, constrained_layout=True)
    for ax, (key, label, scale, unit) in zip(axes, fields):
        rec, new = col(f"rec_{key}", scale), col(f"new_{key}", scale)
        ax.plot(t, rec, color="tab:blue", lw=2.2, alpha=0.6, label="recorded", drawstyle="steps-post")
        ax.plot(t, new, color="tab:red", lw=0.9, ls="--", label="recomputed", drawstyle="steps-post")
        if differs.any():
            lo = np.nanmin(np.concatenate([rec, new])) if np.isfinite(np.concatenate([rec, new])).any() else 0.0
            ax.plot(t[differs], np.full(differs.sum(), lo), "|", color="k", ms=8, label="frame differs")
        ax.set_ylabel(f"{label} ({unit})")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time since the first recorded frame (s)")
    if title:
        fig.suptitle(title)
    if notes:
        axes[0].set_title("   ".join(notes), fontsize=9, loc="left")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
