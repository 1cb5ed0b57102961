"""Adapting to a changed appearance (section 8.2.3, "winter"): a trained model on new objects seen
under the default condition and under the ``winter`` one, before and after
``python -m cap_torch.extend --adapt`` from N category-labelled winter frames.

    python -m cap_torch.sim record --config default --seed 5 --episodes 300 --appearance winter --out datasets/winter
    .venv/bin/python benchmarks/bench_adapt.py --model runs/default/model --dp runs/default/dp/model \\
        --default datasets/new_objects --winter datasets/winter --write docs/results/adapt.md
    .venv/bin/python benchmarks/bench_adapt.py --report --write docs/results/adapt.md   # page from the kept figures

For each seed, both recordings are split by object (60/20/20, that seed): the N adaptation frames
are drawn (that seed) from the category-labelled frames of the winter recording's training
objects, and the figures come from the test objects of both (every ``--every``-th frame):
frame group error (the joint prediction of eq. 62 wrong on any affordance, eq. 64), frame
category error (the posterior's argmax against the true category), object group error (each
episode's frames fused) and the share flagged out of distribution; AUROC of the flag's margin,
winter frames against default ones. DP cannot adapt its categories (it has none): its rows are
its figures on both conditions. Mean +- standard deviation over the seeds.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as train.py: idle threads must not spin

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from cap_torch import metrics  # noqa: E402
from cap_torch.data import load_frames, split_by_object  # noqa: E402
from cap_torch.extend import SPLIT, read_source  # noqa: E402
from cap_torch.extend.adapt import adapt, condition_figures, labelled_frames  # noqa: E402
from cap_torch.models import load_pretrained  # noqa: E402

FIGURES = ("group_error", "category_error", "object_group_error", "flagged")
CONDITIONS = ("default", "winter")


def held_out(frames, seed: int, every: int):
    """The test objects' labelled frames of ``frames`` (the object in view: an outcome reached them;
    split by object with ``seed``), every ``every``-th, as the generalization benchmark scores."""
    train, _, test = split_by_object(frames, SPLIT, seed=seed)
    test = test.subset(np.flatnonzero(test.labelled))
    return train, test.subset(np.arange(0, len(test), every))


def score(model, sets: dict) -> dict:
    """:func:`condition_figures` on each condition's frames, with the flag's AUROC."""
    out = {name: condition_figures(model, frames) for name, frames in sets.items()}
    out["auroc"] = metrics.auroc(-out["winter"].pop("margin"), -out["default"].pop("margin"))
    return out


def run_seed(seed: int, args, pool_source, dp, default, winter) -> dict:
    _, d_test = held_out(default, seed, args.every)
    w_train, w_test = held_out(winter, seed, args.every)
    sets = {"default": d_test, "winter": w_test}
    rows = {"before": score(pool_source.model, sets)}
    if dp is not None:
        rows["dp"] = score(dp, sets)
    for n in args.frames:
        t0 = time.perf_counter()
        used, labels = labelled_frames(w_train, pool_source.model, n, seed)
        model = adapt(pool_source, used, labels)
        rows[f"after {n}"] = {**score(model, sets), "adapt_seconds": time.perf_counter() - t0}
    print(f"seed {seed}: {len(d_test)} default and {len(w_test)} winter test frames", flush=True)
    return rows


def _cell(values) -> str:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if not len(v):
        return "-"
    return f"{100 * v.mean():.1f} ± {100 * v.std():.1f}"


def table(results: list[dict]) -> list[str]:
    names = list(results[0])
    head = ["model"]
    for cond in CONDITIONS:
        head += [f"{cond} {f.replace('_', ' ')}" for f in FIGURES]
    head.append("flag AUROC (winter vs default)")
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for name in names:
        label = {"before": "CA-full, before", "dp": "DP (no categories to adapt)"}.get(name, f"CA-full, {name} winter frames")
        cells = [label]
        for cond in CONDITIONS:
            cells += [_cell([r[name][cond].get(f) for r in results]) for f in FIGURES]
        cells.append(_cell([r[name]["auroc"] for r in results]))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot(results: list[dict], path: Path, frames: list[int]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    xs = [0, *frames]
    for ax, fig_name in zip(axes, ("group_error", "category_error")):
        for cond, style in zip(CONDITIONS, ("-o", "-s")):
            ys = np.array([[r["before" if n == 0 else f"after {n}"][cond][fig_name] for n in xs] for r in results])  # (S, X)
            ax.errorbar(range(len(xs)), 100 * ys.mean(0), yerr=100 * ys.std(0), fmt=style, capsize=3, label=cond)
            if "dp" in results[0] and fig_name in results[0]["dp"][cond]:
                dp = np.array([r["dp"][cond][fig_name] for r in results])
                ax.axhline(100 * dp.mean(), ls=":", color=ax.lines[-1].get_color(), lw=1, label=f"DP, {cond}")
        ax.set_xticks(range(len(xs)), ["before", *map(str, frames)])
        ax.set_xlabel("labelled winter frames")
        ax.set_title(f"frame {fig_name.replace('_', ' ')} (%)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cpu_name() -> str:
    """The processor's model name, and whether it has AVX-512 (Linux), else the platform's word."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine()
    name = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), platform.machine())
    return name + (", AVX-512" if " avx512f" in info else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="runs/default/model", help="the CA-full model (one fit or a pool) to adapt")
    ap.add_argument("--dp", default="runs/default/dp/model", help="a DP model for reference ('' for none)")
    ap.add_argument("--default", default="datasets/new_objects", help="new objects under the default condition")
    ap.add_argument("--winter", default="datasets/winter", help="new objects under the winter condition")
    ap.add_argument("--frames", nargs="*", type=int, default=[20, 50, 200], help="labelled winter frames to adapt from")
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    ap.add_argument("--every", type=int, default=4, help="score every N-th test frame (time)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--write", default=None, help="Markdown page to write (and its PNG beside it, under figures/)")
    ap.add_argument("--report", action="store_true", help="only rewrite --write's page and PNG from its adapt_runs.json")
    args = ap.parse_args()
    if args.report:
        kept = json.loads((Path(args.write).parent / "adapt_runs.json").read_text())
        old = argparse.Namespace(**{**kept["args"], "write": args.write})
        write(old, table(kept["results"]), kept["machine"], kept["results"])
        return
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    source = read_source(args.model)
    dp = load_pretrained(args.dp) if args.dp else None
    default, winter = load_frames(args.default), load_frames(args.winter)
    results = [run_seed(s, args, source, dp, default, winter) for s in args.seeds]
    machine = f"{os.cpu_count()} cores, {cpu_name()}, torch {torch.__version__}, {args.threads} threads"
    lines = table(results)
    print("\n".join(lines))
    print(f"{time.perf_counter() - t0:.0f} s on {machine}")
    if args.write:
        write(args, lines, machine, results)


def write(args, lines, machine, results) -> None:
    """The page, its PNG (under figures/) and the runs' figures (JSON) beside ``args.write``."""
    out = Path(args.write)
    png = out.parent / "figures" / "adapt.png"
    plot(results, png, args.frames)
    (out.parent / "adapt_runs.json").write_text(json.dumps({"args": vars(args), "machine": machine, "results": results},
                                                           indent=1, default=float))
    out.write_text(page(args, lines, machine, results, png.relative_to(out.parent)))
    print(f"wrote {out}, {png}")


def findings(results: list[dict], frames: list[int]) -> list[str]:
    """What the table says, in numbers taken from it (mean over the seeds)."""
    def m(name, cond, fig):
        return 100 * float(np.mean([r[name][cond][fig] for r in results]))

    last = f"after {max(frames)}"
    first = f"after {min(frames)}"
    return [
        f"Read: winter costs the trained model {m('before', 'winter', 'group_error') - m('before', 'default', 'group_error'):.0f} "
        f"points of frame group error and its flag catches {m('before', 'winter', 'flagged'):.0f}% of the winter frames "
        f"(against {m('before', 'default', 'flagged'):.1f}% of the default ones). From {min(frames)} labelled frames the winter "
        f"group error falls from {m('before', 'winter', 'group_error'):.1f}% to {m(first, 'winter', 'group_error'):.1f}% "
        f"({m(last, 'winter', 'group_error'):.1f}% from {max(frames)}), the category error from "
        f"{m('before', 'winter', 'category_error'):.1f}% to {m(first, 'winter', 'category_error'):.1f}%, and "
        f"{m(first, 'winter', 'flagged'):.1f}% of winter frames stay flagged; on the default condition the group error "
        f"goes from {m('before', 'default', 'group_error'):.1f}% to {m(last, 'default', 'group_error'):.1f}% "
        f"(category error {m('before', 'default', 'category_error'):.1f}% to {m(last, 'default', 'category_error'):.1f}%): "
        "the old condition is kept. More frames help little: with the encoder frozen, the winter frames of different "
        "categories lie close together in z, so new components in z cannot separate them as well as the default "
        "condition's; the rest would need the encoder itself to adapt.",
    ]


def page(args, lines, machine, results, png) -> str:
    n_test = results[0]["before"]
    return "\n".join([
        "# Adapting to a changed appearance (winter)", "",
        "Section 8.2.3's change of appearance: the model trained on the default recording (CA-full of "
        f"`make train`, `{args.model}`, DP beside it) meets new objects under the `winter` condition of the simulator "
        "(`sim.appearance`: faded, cooler colours, a pale floor, a dim cold low sun; the same objects, "
        "labels and physics as the default for a seed), notices it through its out-of-distribution flag, "
        "and is adapted with `python -m cap_torch.extend MODEL --adapt winter --dataset DIR --train-frames N` "
        "(`cap_torch/extend/adapt.py`: one mixture component per category for the condition, the old ones "
        "kept, the condition told by the stage-feature Gaussians; encoder and affordance heads frozen).", "",
        "Recordings: `python -m cap_torch.sim record --config default --seed 5 --episodes 300 --appearance winter "
        f"--out datasets/winter`; default condition: `{args.default}` (seed 1). The labelled frames (those an outcome "
        f"reached: the object in view, as in generalization.md) of each seed's test objects, every {args.every}th "
        f"(about {n_test['default']['frames']} default and {n_test['winter']['frames']} winter "
        f"frames); seeds {', '.join(map(str, args.seeds))} (split and frame draw). Errors in %, mean ± std over the seeds.", "",
        f"    python benchmarks/bench_adapt.py --model {args.model} --dp {args.dp} --default {args.default} "
        f"--winter {args.winter} --frames {' '.join(map(str, args.frames))} --every {args.every} --write docs/results/adapt.md", "",
        *lines, "",
        "The AUROC is that of the model's own flag: before adaptation how well it tells winter frames from "
        "default ones, after it how much of that is left (near 50 or below: winter frames score like default ones, "
        "which the adaptation is for).", "",
        *findings(results, args.frames), "",
        f"![errors before and after adaptation]({png})", "",
        f"Machine: {machine}.", "",
    ])


if __name__ == "__main__":
    main()
