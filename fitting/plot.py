"""One figure of a fit: target, fit and |difference| per view, the loss per step, and
each parameter with its std_err."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

import diffhall as dh
from diffhall.outputs import atomic_path

from ._result import FitResult, format_value


def _display(image: np.ndarray) -> np.ndarray:
    """Linear radiance to an sRGB picture in [0, 1] (grey for one channel)."""
    img = np.clip(dh.srgb_encode(np.asarray(image, dtype=float)), 0.0, 1.0)
    if img.shape[-1] == 1:
        return np.repeat(img, 3, axis=-1)
    if img.shape[-1] != 3:
        return np.repeat(img.mean(axis=-1, keepdims=True), 3, axis=-1)
    return img


def _short(value: Any) -> str:
    return format_value(value, digits=4)


def plot_fit(
    result: FitResult, targets: Mapping[str, Any] | Any, path: str | os.PathLike
) -> None:
    """Write the figure of ``result`` to ``path`` (by extension: .png, .pdf, .svg).

    ``targets`` is what :func:`fitting.fit` was given: one image, or camera name ->
    image. The file is written whole or not at all.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    scene = result.scene
    views = dict(targets) if isinstance(targets, Mapping) else {scene.cameras[0].name: targets}
    rows = len(views) + 1
    fig, axes = plt.subplots(rows, 3, figsize=(10, 3.2 * rows), squeeze=False)
    for row, (name, target) in enumerate(views.items()):
        target = np.asarray(target, dtype=float)
        fitted = np.asarray(dh.render(scene, name), dtype=float)
        diff = np.abs(fitted - target).max(axis=-1)
        for col, (img, title) in enumerate([
            (_display(target), f"target ({name})"),
            (_display(fitted), "fit"),
            (diff, f"|difference| (max {diff.max():.2g})"),
        ]):
            ax = axes[row, col]
            ax.imshow(img, cmap="magma" if img.ndim == 2 else None, interpolation="nearest")
            ax.set_title(title, fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
    ax = axes[-1, 0]
    history = [h for h in result.history if h > 0]
    if history:
        ax.semilogy(range(1, len(history) + 1), history, marker=".")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (mean squared residual)")
    ax.set_title(f"{result.solver}: {result.steps} steps", fontsize=9)
    _plot_parameter_paths(axes[-1, 1], result)
    axes[-1, 2].axis("off")
    fig.tight_layout()
    # two lines a parameter: the third column is narrow
    lines = [f"{p}\n  = {_short(v)} ± {_short(result.std_err.get(p))}"
             for p, v in result.params.items()]
    lines += [f"undetermined: {p}" for p in result.undetermined]
    # a figure text, not an axes: tight_layout would shrink the images to fit long lines
    box = axes[-1, 2].get_position()
    fig.text(box.x0, box.y1, "\n".join(lines), va="top", ha="left", fontsize=6,
             family="monospace")
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=fmt, dpi=110)
    finally:
        plt.close(fig)


def _plot_parameter_paths(ax, result: FitResult) -> None:
    """Each fitted value's path over the steps, relative to where it ended (1 = the fit),
    so parameters of different units share one axis."""
    for path, steps in result.param_history.items():
        values = np.asarray(steps, dtype=float).reshape(len(steps), -1)
        if not len(values):
            continue
        final = values[-1]
        for c in range(values.shape[1]):
            if final[c] == 0:
                continue
            label = path if values.shape[1] == 1 else f"{path}[{c}]"
            ax.plot(range(1, len(values) + 1), values[:, c] / final[c], marker=".",
                    markersize=3, label=label)
    ax.axhline(1.0, color="grey", lw=0.5)
    ax.set_xlabel("step")
    ax.set_ylabel("value / fitted value")
    ax.set_title("parameter paths", fontsize=9)
    if ax.lines[:-1]:
        ax.legend(fontsize=5, loc="best")
