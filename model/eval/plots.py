"""The accuracy-threshold curve of pose errors, drawn exactly as `kpgen.model.eval.metrics`
integrates it (a PNG, matplotlib when installed, else OpenCV)."""

from pathlib import Path

import numpy as np

from kpgen.model.eval.metrics import AUC_MAX_THRESHOLD, as_errors, auc


def accuracy_curve(errors, max_threshold: float = AUC_MAX_THRESHOLD):
    """The accuracy-threshold step curve of the errors (n,) m as polyline vertices: thresholds
    x (k,) m from 0 to ``max_threshold`` and y (k,) the percent of errors <= x, with a vertical
    step at each error, so that the polyline is the curve exactly and its area
    (trapezoids) / ``max_threshold`` is ``auc(errors, method="exact")``."""
    e = np.sort(as_errors(errors))
    n = max(e.size, 1)
    inside = np.unique(e[(e > 0) & (e <= max_threshold)])
    before = 100.0 * np.searchsorted(e, inside, side="left") / n
    after = 100.0 * np.searchsorted(e, inside, side="right") / n
    x = np.concatenate([[0.0], np.repeat(inside, 2), [max_threshold]])
    y = np.concatenate([[100.0 * np.sum(e <= 0) / n], np.column_stack([before, after]).reshape(-1),
                        [100.0 * np.sum(e <= max_threshold) / n]])
    return x, y


def curve_label(name: str, errors, max_threshold: float = AUC_MAX_THRESHOLD) -> str:
    """The legend of a curve: the area under it (what is drawn, `auc` "exact"), then PoseCNN's
    VOCap figure that papers report, and the number of instances."""
    e = as_errors(errors)
    return (f"{name}: area {auc(e, max_threshold, 'exact'):.1f} (VOCap {auc(e, max_threshold):.1f}), "
            f"n={e.size}")


def accuracy_threshold_plot(curves: dict, path, max_threshold: float = AUC_MAX_THRESHOLD,
                            title: str = "accuracy-threshold curve") -> Path:
    """Write a PNG of accuracy (percent) against threshold (m) for each name -> errors (n,) m
    of ``curves``: the exact step curve (`accuracy_curve`), its area in its legend
    (`curve_label`). matplotlib (Agg) when installed, else an OpenCV drawing."""
    path = Path(path)
    data = {name: accuracy_curve(e, max_threshold) for name, e in curves.items()}
    labels = {name: curve_label(name, e, max_threshold) for name, e in curves.items()}
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError:
        return _plot_cv2(data, labels, path, max_threshold, title)
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=100)
    for name, (taus, acc) in data.items():
        ax.plot(taus * 100.0, acc, label=labels[name])
    ax.set(xlabel="threshold (cm)", ylabel="accuracy (%)", xlim=(0, max_threshold * 100), ylim=(0, 100),
           title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return path


def _plot_cv2(data: dict, labels: dict, path: Path, max_threshold: float, title: str) -> Path:
    """`accuracy_threshold_plot` drawn with OpenCV (no matplotlib)."""
    import cv2

    w, h, m = 640, 480, 60
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.rectangle(img, (m, m // 2), (w - m // 2, h - m), (0, 0, 0), 1)
    colours = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
    for i, (name, (taus, acc)) in enumerate(data.items()):
        x = m + taus / max_threshold * (w - 1.5 * m)
        y = (h - m) - acc / 100.0 * (h - 1.5 * m)
        pts = np.stack([x, y], 1).round().astype(np.int32)
        colour = colours[i % len(colours)][::-1]
        cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        cv2.putText(img, labels[name], (m + 10, h - m - 15 - 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                    cv2.LINE_AA)
    cv2.putText(img, title, (m, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"threshold 0..{max_threshold * 100:g} cm", (w // 2 - 60, h - 20), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "accuracy 0..100 %", (5, m // 2 + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return path
