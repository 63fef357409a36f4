"""A run folder's results: ``metrics.csv``, the per-epoch summary (mean and 95% t-interval of
J and L over runs) and the J / L plots."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import torch


def t_interval(values: torch.Tensor, confidence: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the t-interval over the first dim."""
    v = values.double()
    n = v.numel()
    mean = float(v.mean())
    if n < 2:
        return mean, 0.0
    from scipy.stats import t

    half = float(t.ppf(0.5 + confidence / 2, n - 1)) * float(v.std(unbiased=True)) / math.sqrt(n)
    return mean, half


def write_metrics(folder: Path, metrics: list[tuple[int, int, float, float]]) -> None:
    """``folder/metrics.csv``: one row (epoch, run, J, L) per evaluation of a run."""
    with open(Path(folder) / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["epoch", "run", "J", "L"])
        w.writerows(metrics)


def read_metrics(folder: Path) -> list[tuple[int, int, float, float]]:
    """The rows written by :func:`write_metrics`."""
    with open(Path(folder) / "metrics.csv", newline="") as f:
        return [(int(r["epoch"]), int(r["run"]), float(r["J"]), float(r["L"])) for r in csv.DictReader(f)]


def summarize(metrics: list[tuple[int, int, float, float]]) -> dict:
    """Per epoch mean and 95% t-interval of J and L over runs."""
    epochs = sorted({m[0] for m in metrics})
    out: dict = {"epochs": epochs, "J_mean": [], "J_ci": [], "L_mean": [], "L_ci": [], "runs": 0}
    for e in epochs:
        rows = [m for m in metrics if m[0] == e]
        j, jc = t_interval(torch.tensor([m[2] for m in rows]))
        length, lc = t_interval(torch.tensor([m[3] for m in rows]))
        out["J_mean"].append(j)
        out["J_ci"].append(jc)
        out["L_mean"].append(length)
        out["L_ci"].append(lc)
        out["runs"] = len(rows)
    return out


METRIC_LABELS = {"J": "J (discounted return per evaluation episode)", "L": "L (episode length, steps)"}


def plot_curves(summaries: dict[str, dict], folder: Path, prefix: str = "",
                published: dict[str, dict] | None = None) -> list[Path]:
    """J and L per epoch, mean with 95% CI band, one line per summary; writes
    ``folder/<prefix>J.png`` and ``<prefix>L.png``. ``published``: by label, a published final
    result (``{"J": mean, "J_ci": half-width, "L": mean}``) drawn at the last epoch in the
    line's colour (a bar for J's interval, a diamond for the mean).

    Epochs are integer ticks; a band is clipped to the metric's possible range where the
    summary has one (``J_range`` / ``L_range``: ``[low, high]``, ``None`` for unbounded), as
    the t-interval of a few runs may reach past it; the legend gives the number of runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    runs = {s.get("runs") for s in summaries.values()}
    same_runs = len(runs) == 1
    n_runs = next(iter(runs)) if same_runs else None
    paths = []
    for metric in ("J", "L"):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for label, s in summaries.items():
            x = s["epochs"]
            m = torch.tensor(s[f"{metric}_mean"], dtype=torch.float64)
            c = torch.tensor(s[f"{metric}_ci"], dtype=torch.float64)
            low, high = (list(s.get(f"{metric}_range") or [None, None]) + [None, None])[:2]
            lo = (m - c).clamp(min=low) if low is not None else m - c
            hi = (m + c).clamp(max=high) if high is not None else m + c
            line, = ax.plot(x, m, marker="o" if len(x) <= 12 else None, markersize=3,
                            label=label if same_runs else f"{label} (n = {s.get('runs')} runs)")
            ax.fill_between(x, lo, hi, alpha=0.25, color=line.get_color(), linewidth=0)
            ref = (published or {}).get(label)
            if ref and ref.get(metric) is not None:
                ax.errorbar([x[-1]], [ref[metric]], yerr=[[ref.get(f"{metric}_ci") or 0.0]], fmt="D",
                            color=line.get_color(), markerfacecolor="white", markersize=5, capsize=3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("epoch (0: before learning)")
        ax.set_ylabel(METRIC_LABELS[metric])
        ax.grid(alpha=0.3)
        title = "mean ± 95% CI" + (f", n = {n_runs} runs" if same_runs else "")
        if published:
            title += "; ◇ published final"
        ax.legend(title=title, fontsize=8, title_fontsize=8)
        fig.tight_layout()
        path = Path(folder) / f"{prefix}{metric}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths
