"""Draw docs/architecture.png: the rooms, the files that cross between them, and the shared core.

    .venv/bin/python scripts/architecture_figure.py [--out docs/architecture.png]

Boxes are packages (blue), files on disk (yellow) and the shared core modules (grey); solid
arrows carry files, dashed arrows are imports. The picture is described in docs/architecture.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

ROOM = "#dbe8f6"
ROOM_EDGE = "#2f5d8a"
FILE = "#fff2c6"
FILE_EDGE = "#a07a00"
CORE = "#ececec"
CORE_EDGE = "#555555"
DATA = "#1f5fa8"
IMPORT = "#777777"


def box(ax, x, y, w, h, title, lines=(), *, face=ROOM, edge=ROOM_EDGE, size=13, sub=10.5, mono=False):
    """A rounded box with a bold title and smaller lines below it; returns its (x, y, w, h)."""
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.2,rounding_size=1.2",
                                facecolor=face, edgecolor=edge, linewidth=1.6))
    top = y + h - 1.6
    ax.text(x + w / 2, top, title, ha="center", va="top", fontsize=size, fontweight="bold",
            family="monospace" if mono else None)
    for i, line in enumerate(lines):
        ax.text(x + w / 2, top - 3.1 - 2.45 * i, line, ha="center", va="top", fontsize=sub)
    return x, y, w, h


def arrow(ax, start, end, *, data=True, label=None, label_at=0.5, dx=0.0, dy=1.0, rad=0.0):
    """Solid blue for files that move, dashed grey for imports."""
    ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=18,
                                 color=DATA if data else IMPORT, linewidth=2.2 if data else 1.5,
                                 linestyle="-" if data else (0, (4, 3)),
                                 connectionstyle=f"arc3,rad={rad}", shrinkA=2, shrinkB=2))
    if label:
        mx = start[0] + (end[0] - start[0]) * label_at + dx
        my = start[1] + (end[1] - start[1]) * label_at + dy
        ax.text(mx, my, label, ha="center", va="bottom", fontsize=10, style="italic",
                color=DATA if data else IMPORT,
                bbox=dict(facecolor="white", edgecolor="none", pad=0.6, alpha=0.9))


def right(b, f=0.5):
    return b[0] + b[2] + 0.2, b[1] + b[3] * f


def left(b, f=0.5):
    return b[0] - 0.2, b[1] + b[3] * f


def top(b, f=0.5):
    return b[0] + b[2] * f, b[1] + b[3] + 0.2


def bottom(b, f=0.5):
    return b[0] + b[2] * f, b[1] - 0.2


def draw(out: Path) -> Path:
    fig = plt.figure(figsize=(16, 10), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, 160)
    ax.set_ylim(0, 100)
    ax.axis("off")

    ax.text(80, 98, "cap_torch: rooms, the files that cross between them, and the shared core",
            ha="center", va="top", fontsize=16, fontweight="bold")

    # --- the rooms and the files between them (data flows left to right) --------------------
    sim = box(ax, 2, 64, 25, 23, "cap_torch.sim",
              ["MuJoCo office world,", "affordance probes,", "episodes, recording", "",
               "python -m cap_torch.sim record"])
    dataset = box(ax, 35, 66, 21, 19, "LeRobot dataset", ["datasets/NAME", "features of schema.py",
                                                          "written / read by data/"],
                  face=FILE, edge=FILE_EDGE)
    models = box(ax, 68, 64, 27, 23, "cap_torch.models",
                 ["encoder, mixture category head,", "affordance heads, fit, export", "",
                  "train.py (models.learners)"])
    model_dir = box(ax, 104, 64, 23, 23, "runs/NAME/model",
                    ["config.json +", "model.safetensors", "or ensemble.json +", "member0/, member1/ ...",
                     "model.onnx"], face=FILE, edge=FILE_EDGE)
    predict = box(ax, 136, 64, 22, 23, "cap_torch.predict",
                  ["load_pretrained, then", "eqs. 60-62 per frame", "or --per-episode", "",
                   "python -m cap_torch.predict"])

    nav = box(ax, 2, 36, 25, 21, "cap_torch.nav",
              ["outdoor terrain (ch. III),", "online traversability, A*;", "its own LeRobot runs,",
               "docs/nav/report.md", "python -m cap_torch.nav"])
    classic = box(ax, 35, 36, 22, 21, "cap_torch.classic",
                  ["histograms, GMM EM,", "IRLS, Table 4's", "algorithms (NumPy)", "",
                   "python -m cap_torch.classic"])
    experiments = box(ax, 68, 36, 27, 21, "cap_torch.experiments",
                      ["protocols, runner, cache,", "claims, report; learners", "via interface.py", "",
                       "python -m cap_torch.experiments"])
    report = box(ax, 104, 38, 23, 17, "DIR/report.md",
                 ["tables, claims,", "figures/*.png", "(docs/results/)"], face=FILE, edge=FILE_EDGE)
    box(ax, 136, 38, 22, 17, "benchmarks/",
                ["bench_*.py scripts:", "import any room,", "print the figures"])

    arrow(ax, right(sim), left(dataset), label="writes", dy=0.8)
    arrow(ax, right(dataset), left(models), label="load_frames", dy=0.8)
    arrow(ax, right(models), left(model_dir), label="saves", dy=0.8)
    arrow(ax, right(model_dir), left(predict), label="reads", dy=0.8)
    arrow(ax, bottom(dataset, 0.8), top(experiments, 0.25), label="load_frames", label_at=0.45, dx=5.5, dy=-1.2)
    arrow(ax, right(experiments), left(report), label="writes", dy=0.8)
    arrow(ax, bottom(models, 0.6), top(experiments, 0.6), data=False, label="imports", label_at=0.5, dx=4.5, dy=-1.2)
    arrow(ax, right(classic), left(experiments), data=False, label="imports", dy=0.8)
    arrow(ax, top(nav), bottom(sim), data=False, label="sim.gl only", dy=-1.2)

    # --- the shared core ---------------------------------------------------------------------
    ax.add_patch(FancyBboxPatch((2, 2), 156, 27, boxstyle="round,pad=0.2,rounding_size=1.5",
                                facecolor="#f7f7f7", edgecolor=CORE_EDGE, linewidth=1.2, linestyle=(0, (5, 3))))
    ax.text(4, 27.6, "shared core (cap_torch/*.py, data/): every room imports from here; it imports no room",
            ha="left", va="top", fontsize=12.5, fontweight="bold")
    ax.text(156, 27.6, "exception: prediction.py loads cap_torch.models lazily", ha="right", va="top",
            fontsize=11, style="italic", color=IMPORT)
    row1 = [("schema.py", "the dataset schema"), ("data/", "Frames, writer, reader"),
            ("lerobot_shim.py", "bulk save_episode"), ("interface.py", "Factors, FittedModel"),
            ("inference.py", "eqs. 60-62, fuse_tracks"), ("metrics.py", "errors, ECE, AUROC")]
    row2 = [("rules.py", "rule-breaking variants"), ("utility.py", "category utility"),
            ("config.py", "presets, --key=value"), ("errors.py", "CapError, run_cli"),
            ("atomic.py", "atomic writes"), ("locks.py", "one writer per folder")]
    w, gap = 24.0, 1.9
    for row, y in ((row1, 13.6), (row2, 3.6)):
        for i, (name, what) in enumerate(row):
            x = 4 + i * (w + gap)
            ax.add_patch(FancyBboxPatch((x, y), w, 8.4, boxstyle="round,pad=0.15,rounding_size=0.8",
                                        facecolor=CORE, edgecolor=CORE_EDGE, linewidth=1.1))
            ax.text(x + w / 2, y + 6.2, name, ha="center", va="center", fontsize=12, family="monospace",
                    fontweight="bold")
            ax.text(x + w / 2, y + 2.4, what, ha="center", va="center", fontsize=10.5)

    # --- legend --------------------------------------------------------------------------------
    ax.plot([104, 112], [33.2, 33.2], color=DATA, lw=2.2)
    ax.text(113, 33.2, "files on disk", va="center", fontsize=10.5)
    ax.plot([128, 136], [33.2, 33.2], color=IMPORT, lw=1.5, linestyle=(0, (4, 3)))
    ax.text(137, 33.2, "Python imports", va="center", fontsize=10.5)

    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "docs" / "architecture.png")
    print(draw(ap.parse_args().out))


if __name__ == "__main__":
    main()
