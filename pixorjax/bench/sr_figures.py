"""The figures of the super-resolution evaluation (paper Fig. 6 and 7): latency per scale
and method (:func:`plot_latency`) and the images of one held-out pair side by side
(:func:`plot_comparison`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_latency(summary: dict, path, title: str = "") -> Path:
    """Fig. 6: median latency per scale, stacked partial image + SR, next to full DVR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.io.safe_io import save_figure

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bars = [("(a) ray-cast", "partial_a_dvr"), ("(a) cached", "partial_a_cached"),
            ("(b) cluster", "partial_b_cluster")]
    scales = list(summary)
    fig, ax = plt.subplots(figsize=(2.2 + 2.4 * len(scales), 3.6))
    width = 0.2
    for i, s in enumerate(scales):
        t = summary[s]["median_time_s"]
        ax.bar(i - 1.5 * width, t["full_dvr"] * 1e3, width, color="0.6",
               label="full-res DVR" if i == 0 else None)
        for j, (name, key) in enumerate(bars):
            x = i + (j - 0.5) * width
            ax.bar(x, t[key] * 1e3, width, color=f"C{j}", label=name if i == 0 else None)
            ax.bar(x, t["sr"] * 1e3, width, bottom=t[key] * 1e3, color=f"C{j}", alpha=0.4,
                   hatch="//", label="+ SR network" if i == 0 and j == 2 else None)
    ax.set_xticks(range(len(scales)), [f"x{s}" for s in scales])
    ax.set_ylabel("median latency (ms)")
    ax.set_title(title or "partial image + super-resolution")
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close("all")
    return out


def plot_comparison(images: dict, path, title: str = "") -> Path:
    """Fig. 7: per scale, exact | input (a) | bicubic(a) | SR(a) | input (b) | SR(b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.core.image import over_background
    from pixorjax.io.safe_io import save_figure

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = [("exact", "exact DVR", None), ("input_a", "input (a)", None),
            ("bicubic_a", "bicubic (a)", "bicubic_a"), ("sr_a", "SR (a)", "sr_a"),
            ("input_b", "input (b)", "input_b_vs_a"), ("sr_b", "SR (b)", "sr_b")]
    scales = list(images)
    fig, axes = plt.subplots(len(scales), len(cols), figsize=(2.0 * len(cols),
                                                               2.5 * len(scales)),
                             squeeze=False)
    for r, s in enumerate(scales):
        im = images[s]
        for c, (key, name, score) in enumerate(cols):
            ax = axes[r, c]
            ax.imshow(np.clip(over_background(im[key]), 0, 1), interpolation="nearest")
            label = f"{name} x{s}" if key != "exact" else name
            if score is not None:
                sc = im["scores"][score]
                label += f"\n{sc['psnr']:.2f} dB" + (" vs (a)" if key == "input_b" else "")
            ax.set_title(label, fontsize=7)
            ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close("all")
    return out
