"""Figures: one run's (cdvsim run) and the comparisons of the paper's Figs. 6-20 (reproduce).

All figures are written atomically as PNG (a temporary file, then renamed).
"""
from __future__ import annotations

import io
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .metrics import atomic_write

COLORS = {"IBTSMC": "tab:red", "ABTSMC": "tab:blue", "IBC": "tab:green"}
LABELS = {"IBTSMC": "I-BTSMC", "ABTSMC": "A-BTSMC", "IBC": "I-BC"}
UNITS = {1: "m", 2: "m/s", 3: "m/s²", 4: "m/s³ ", 5: "", 6: ""}


def pyplot():
    """matplotlib.pyplot on the Agg backend (imported on first use: no display, no cost
    for runs without figures)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


@dataclass
class Series:
    """One run's recorded columns as arrays."""
    label: str
    columns: list[str]
    t: np.ndarray
    data: np.ndarray

    @classmethod
    def of(cls, label, columns, times, rows) -> "Series":
        data = np.asarray(rows, dtype=float).reshape(len(rows), len(columns))
        return cls(label, list(columns), np.asarray(times, dtype=float), data)

    def has(self, name: str) -> bool:
        return name in self.columns

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    @property
    def color(self):
        return COLORS.get(self.label)

    @property
    def name(self) -> str:
        return LABELS.get(self.label, self.label)


def save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    pyplot().close(fig)
    atomic_write(Path(path), buf.getvalue())


def _draw(job: tuple):
    fn, args, kwargs = job
    return fn(*args, **kwargs)


def _drawing_worker() -> None:
    """In a figure process: the parent decides what a stop does (it ends the pool, or, in
    `cdvsim run`'s shielded writing, waits for it): a forked child would otherwise run the
    parent's stop handler."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def draw(jobs: Sequence[tuple], processes: int = 1) -> list:
    """Call every job (fn, args, kwargs), each drawing and saving its own figures, and return
    their results in order. With processes > 1 in that many processes, started by the
    platform's default method (multiprocessing's: fork on Linux up to Python 3.13, so that
    matplotlib, imported here first, is imported once; spawn on macOS and Windows): the
    figures are independent, and each job's arguments are pickled to it."""
    # (a daemonic process, e.g. a multiprocessing pool's worker, may not start processes)
    pool = None
    if processes > 1 and len(jobs) > 1 and not mp.current_process().daemon:
        pyplot()   # (imported before a fork: the children inherit it)
        try:
            pool = mp.get_context().Pool(processes=min(processes, len(jobs)),
                                         initializer=_drawing_worker)
        except (OSError, ImportError, NotImplementedError):
            pool = None   # (no working semaphores here, e.g. no /dev/shm: drawn in this one)
    if pool is None:
        return [_draw(job) for job in jobs]
    with pool:
        return pool.map(_draw, jobs, chunksize=1)


def _reference(s: Series) -> np.ndarray | None:
    """x1d = x1 - z1 (the controller's own reference, built in or external)."""
    if s.has("plant.x1") and s.has("controller.z1"):
        return s["plant.x1"] - s["controller.z1"]
    if s.has("controller.x1d"):
        return s["controller.x1d"]
    return None


def tracking(runs: Sequence[Series], path: Path, title: str, zoom: tuple[float, float]) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ref = next((r for r in (_reference(s) for s in runs) if r is not None), None)
    if ref is not None:
        ax.plot(runs[0].t, ref, "k--", lw=1.5, label="reference $x_{1d}$")
    for s in runs:
        if s.has("plant.x1"):
            ax.plot(s.t, s["plant.x1"], color=s.color, lw=1.1, label=s.name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("$x_1$ (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    # zoomed inset
    ins = ax.inset_axes([0.58, 0.08, 0.38, 0.38])
    for s in runs:
        m = (s.t >= zoom[0]) & (s.t <= zoom[1])
        if s.has("plant.x1") and m.any():
            ins.plot(s.t[m], s["plant.x1"][m], color=s.color, lw=1.0)
    if ref is not None:
        m = (runs[0].t >= zoom[0]) & (runs[0].t <= zoom[1])
        ins.plot(runs[0].t[m], ref[m], "k--", lw=1.0)
    ins.set_title(f"zoom {zoom[0]:g}-{zoom[1]:g} s", fontsize=8)
    ins.tick_params(labelsize=7)
    ins.grid(alpha=0.3)
    save(fig, path)


def errors(runs: Sequence[Series], path: Path, title: str, which: Sequence[int],
           zoom: tuple[float, float] | None = None) -> None:
    """z_i against time; with `zoom`, an enlarged inset of that interval in each panel."""
    plt = pyplot()
    fig, axes = plt.subplots(len(which), 1, figsize=(8, 2.3 * len(which)), sharex=True,
                             squeeze=False)
    for ax, i in zip(axes[:, 0], which):
        c = f"controller.z{i}"
        for s in runs:
            if s.has(c):
                ax.plot(s.t, s[c], color=s.color, lw=0.9, label=s.name)
        ax.set_ylabel(f"$z_{i}$")
        ax.grid(alpha=0.3)
        if zoom and any(s.has(c) for s in runs):
            ins = ax.inset_axes([0.5, 0.1, 0.3, 0.38])
            for s in runs:
                m = (s.t >= zoom[0]) & (s.t <= zoom[1])
                if s.has(c) and m.any():
                    ins.plot(s.t[m], s[c][m], color=s.color, lw=0.7)
            ins.tick_params(labelsize=6)
            ins.grid(alpha=0.3)
            ins.set_title(f"{zoom[0]:g}-{zoom[1]:g} s", fontsize=7, pad=2)
    axes[0, 0].set_title(title)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    save(fig, path)


def bars(summaries: Sequence[dict], path: Path, title: str, which: Sequence[int]) -> None:
    """Steady-state mean |e|, max |e| and MSE of z_i per controller (log scale)."""
    plt = pyplot()
    keys = (("mean_abs", "mean |e|"), ("max_abs", "max |e|"), ("mse", "MSE"))
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.8))
    width = 0.8 / max(1, len(summaries))
    x = np.arange(len(which))
    for ax, (key, lab) in zip(axes, keys):
        positive = True
        for j, sm in enumerate(summaries):
            vals = [sm.get("errors", {}).get(f"z{i}", {}).get(key) for i in which]
            vals = [np.nan if v is None else v for v in vals]
            positive = positive and all(not (v <= 0) for v in vals)
            ax.bar(x + (j - (len(summaries) - 1) / 2) * width, vals, width,
                   color=COLORS.get(sm["controller"]), label=LABELS.get(sm["controller"],
                                                                       sm["controller"]))
        ax.set_xticks(x, [f"$z_{i}$" for i in which])
        if positive:   # a zero (an error the controller does not define) needs a linear axis
            ax.set_yscale("log")
        ax.set_title(lab)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    w = summaries[0]["window"] if summaries else None
    fig.suptitle(f"{title} (window {w[0]:g}-{w[1]:g} s)" if w else title)
    fig.tight_layout()
    save(fig, path)


def estimation(s: Series, path: Path, title: str) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for ax, d in zip(axes, ("d2", "d4", "d6")):
        if s.has(f"plant.{d}"):
            ax.plot(s.t, s[f"plant.{d}"], "k-", lw=1.3, label=f"${d[0]}_{d[1]}$ (truth)")
        if s.has(f"controller.{d}_hat"):
            ax.plot(s.t, s[f"controller.{d}_hat"], color=s.color or "tab:red", lw=1.0, ls="--",
                    label=f"$\\hat d_{d[1]}$ ({s.name})")
        ax.set_ylabel(f"${d[0]}_{d[1]}$")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    save(fig, path)


def control_input(runs: Sequence[Series], path: Path, title: str, tau_max: float | None,
                  labels: Sequence[str] | None = None, zoom: tuple[float, float] | None = None) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(2 if zoom else 1, 1, figsize=(8, 6 if zoom else 3.8), squeeze=False)
    styles = ["tab:red", "tab:gray", "tab:blue", "tab:green"]
    for row, ax in enumerate(axes[:, 0]):
        for j, s in enumerate(runs):
            if not s.has("controller.u"):
                continue
            m = np.ones_like(s.t, dtype=bool) if row == 0 else (s.t >= zoom[0]) & (s.t <= zoom[1])
            ax.plot(s.t[m], s["controller.u"][m], color=styles[j % len(styles)],
                    lw=1.0 if j == 0 else 0.8, alpha=1.0 if j == 0 else 0.8,
                    label=(labels[j] if labels else s.name))
        if tau_max is not None:
            for sign in (1, -1):
                ax.axhline(sign * tau_max, color="k", ls=":", lw=1.0,
                           label=r"$\pm\tau_m$" if sign == 1 else None)
        ax.set_ylabel("u (N·m)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(title)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    if zoom:
        axes[1, 0].set_title(f"first {zoom[1] - zoom[0]:g} s", fontsize=9)
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    save(fig, path)


def tensions(runs: Sequence[Series], path: Path, titles: Sequence[str]) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(3, len(runs), figsize=(5.5 * len(runs), 7), sharex=True,
                             squeeze=False)
    for col, (s, ttl) in enumerate(zip(runs, titles)):
        for row, f in enumerate(("F1", "F2", "F3")):
            ax = axes[row, col]
            if s.has(f"plant.{f}"):
                ax.plot(s.t, s[f"plant.{f}"], color="tab:purple", lw=0.9)
            ax.set_ylabel(f"${f[0]}_{f[1]}$ (N)")
            ax.grid(alpha=0.3)
        axes[0, col].set_title(ttl)
        axes[-1, col].set_xlabel("t (s)")
    fig.tight_layout()
    save(fig, path)


def run_figures(out: Path, summ: dict, columns, times, rows, tau_max,
                processes: int = 1) -> list[Path]:
    """The figures of one run: tracking, errors, estimation, input, tensions (`draw`: with
    processes > 1 in that many processes, the six-panel errors figure first)."""
    s = Series.of(summ.get("controller") or "run", columns, times, rows)
    name = f"{summ['scenario']} {LABELS.get(summ.get('controller'), summ.get('controller') or '')}" \
           f" ({summ.get('preset')}, {summ['mode']})"
    w = summ["window"]
    out = Path(out)
    jobs = {}   # figure -> (fn, args, kwargs), the six-panel errors figure first
    if any(s.has(f"controller.z{i}") for i in range(1, 7)):
        jobs["errors"] = (errors, ([s], out / "errors.png", f"tracking errors, {name}",
                                   range(1, 7)), {"zoom": tuple(w)})
    if s.has("plant.x1"):
        jobs["tracking"] = (tracking, ([s], out / "tracking.png", f"tracking, {name}",
                                       (w[0], min(w[0] + 0.5, w[1]))), {})
    if s.has("controller.d2_hat"):
        jobs["estimation"] = (estimation, (s, out / "estimation.png",
                                           f"disturbance estimation, {name}"), {})
    if s.has("controller.u"):
        jobs["input"] = (control_input, ([s], out / "input.png", f"control input, {name}",
                                         tau_max),
                         {"zoom": (times[0], min(times[0] + 2.0, times[-1])) if len(times) > 1
                          else None})
    if s.has("plant.F1"):
        jobs["tensions"] = (tensions, ([s], out / "tensions.png", [f"cable tensions, {name}"]),
                            {})
    draw(list(jobs.values()), processes)
    return [out / f"{f}.png" for f in ("tracking", "errors", "estimation", "input", "tensions")
            if f in jobs]
