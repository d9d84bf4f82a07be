"""Learning-curve PNGs from metrics.jsonl files (used by hp-run and the bench scripts)."""

from __future__ import annotations

from pathlib import Path

from agent_worker.metrics import read_metrics


def plot_learning_curves(
    metric_files: dict[str, Path],
    path: Path,
    title: str,
    keys: tuple[str, ...] = ("test_success", "test_success_direct", "train_success"),
) -> bool:
    """One line per (run, key); x = training episodes. Returns False if nothing to plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    drawn = 0
    for name, file in metric_files.items():
        rows = read_metrics(file)
        for key, style in zip(keys, ("-", "--", ":")):
            points = [(r["episodes"], r[key]) for r in rows if key in r]
            if points:
                x, y = zip(*points)
                ax.plot(x, y, style, label=f"{name} {key}")
                drawn += 1
    if not drawn:
        plt.close(fig)
        return False
    ax.set_xlabel("training episodes (per worker)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True
