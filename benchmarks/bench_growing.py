"""Growing a trained model, measured on new objects (section 6.6 and eq. 61).

Two figures, each against its baseline, mean ± std over split seeds:

1. **New affordances from few frames** (the seed's claim: the categorisation learns a new
   affordance from 10 examples better than direct perception from 100). ``cap_torch.extend``'s
   own :func:`~cap_torch.extend.grow_affordance` (what ``python -m cap_torch.extend MODEL
   --new-affordance NAME --train-frames N --seed S`` runs) learns each of the affordances the
   model was not trained on from N frames of the recording's training objects, on the CA model
   (CA-chain or CA-full chosen on validation, as the command does) and on the DP model (one
   logistic probe on its frozen embedding); the test error is on the held-out objects. One
   command is also run as a subprocess and must print the same test error.
2. **Which experiment next** (eq. 61). The models grown with every new affordance (from
   ``--order-frames`` frames) predict all K affordances of each test frame; experiments are
   then made one after another, each revealing the frame's recorded outcome, and the error on
   the still unmeasured affordances is taken after 0, 1 and 2 experiments, for the order
   :func:`cap_torch.inference.expected_gain` chooses (greedy, unit cost), a random order, and
   the fixed order of the schema. For DP a measurement says nothing about the others.

    .venv/bin/python benchmarks/bench_growing.py --write docs/results/growing.md

The CA model defaults to ``runs/default/model`` (``make train``'s CA-full) and the DP model to
``runs/default/dp/model``; the recording to ``datasets/new_objects`` (sim seed 1, objects the
models never saw).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _timing import machine  # noqa: E402

from cap_torch import inference  # noqa: E402
from cap_torch.extend import (  # noqa: E402
    Source,
    embed_members,
    factors_from_z,
    grow_affordance,
    read_frames,
    read_source,
    split_rows,
)

FRAMES = (10, 25, 50, 100, 200, 400)




def mean_std(values) -> str:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if not len(v):
        return "-"
    return f"{100 * v.mean():.1f} ± {100 * v.std(ddof=1):.1f}" if len(v) > 1 else f"{100 * v.mean():.1f}"


# -- 1. the learning curve -----------------------------------------------------------------------

def learning_curve(sources: dict[str, Source], frames, embeddings: dict, names, sizes, seeds) -> list[dict]:
    rows = []
    jobs = [(label, name, n, s) for label in sources for name in names for n in sizes for s in seeds]
    for label, name, n, seed in tqdm(jobs, desc="new affordances", unit="fit"):
        _, rec = grow_affordance(sources[label], frames, name, seed=seed, train_frames=n, embeddings=embeddings[label])
        t = rec["test"]
        rows.append({"model": label, "affordance": name, "frames": n, "seed": seed, "kept": rec["learner"],
                     "error": t[rec["learner"]]["error"], "nll": t[rec["learner"]]["nll"],
                     "candidates": {k: v["error"] for k, v in t.items()}, "test_frames": t[rec["learner"]]["frames"]})
    return rows


def cli_check(model: Path, dataset: Path, name: str, n: int, seed: int) -> float:
    """The test error ``python -m cap_torch.extend`` prints for one draw."""
    with tempfile.TemporaryDirectory(dir=ROOT) as tmp:
        out = subprocess.run([sys.executable, "-m", "cap_torch.extend", str(model), "--new-affordance", name, "--dataset", str(dataset),
                              "--out", str(Path(tmp) / "grown"), "--train-frames", str(n), "--seed", str(seed)],
                             cwd=ROOT, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"python -m cap_torch.extend failed: {out.stderr.strip()}")
    m = re.search(r"test error ([0-9.]+)%", out.stdout)
    if not m:
        raise SystemExit(f"python -m cap_torch.extend printed no test error: {out.stdout!r}")
    return float(m.group(1)) / 100


# -- 2. the experiment order ---------------------------------------------------------------------

def grown_with(source: Source, frames, names, n: int, seed: int, embeddings) -> Source:
    """``source`` with every affordance of ``names`` learned from ``n`` frames (draw ``seed``)."""
    for name in names:
        model, _ = grow_affordance(source, frames, name, seed=seed, train_frames=n, embeddings=embeddings)
        source = Source(source.path, model, list(getattr(model, "members", [model])), source.meta)
    return source


def order_errors(log_post, logits, y, how: str, steps: int, rng: np.random.Generator, fixed: list[int]) -> list[float]:
    """Error on the unmeasured affordances (mean over frames of their mean) after 0..steps
    experiments made in order ``how`` ("chosen", "random" or "fixed"), each revealing ``y``."""
    b, k = y.shape
    observed = torch.zeros(b, k, dtype=torch.float64)
    mask = torch.zeros(b, k, dtype=torch.bool)
    yt = torch.from_numpy(y)
    out = []
    for step in range(steps + 1):
        p = inference.conditional(log_post, logits, observed, mask)  # eq. 61: p(a^j = 1 | x, a^S)
        wrong = ((p > 0.5) != (yt > 0.5)) & ~mask
        out.append(float((wrong.sum(1).double() / (~mask).sum(1).double()).mean()))
        if step == steps:
            break
        if how == "chosen":
            gain = inference.expected_gain(log_post, logits, observed, mask, objective="error")  # NaN where measured
            pick = torch.where(mask, torch.full_like(gain, -math.inf), gain).argmax(1)  # ties: the lowest index
        elif how == "random":
            free = [np.flatnonzero(~mask[i].numpy()) for i in range(b)]
            pick = torch.tensor([int(rng.choice(f)) for f in free])
        else:
            pick = torch.full((b,), fixed[step], dtype=torch.long)
        rows = torch.arange(b)
        mask[rows, pick] = True
        observed[rows, pick] = yt[rows, pick]
    return out


def experiment_order(sources: dict[str, Source], frames, embeddings: dict, names, n: int, seeds, steps: int) -> list[dict]:
    rows = []
    for seed in tqdm(seeds, desc="experiment order", unit="seed"):
        grown = {label: grown_with(src, frames, names, n, seed, embeddings[label]) for label, src in sources.items()}
        affs = list(grown["CA"].model.config.affordances)
        cols = [list(frames.affordance_names).index(a) for a in affs]
        every = np.flatnonzero(frames.affordance_mask[:, cols].all(1))
        test = split_rows(frames.subset(every), seed)[2]
        rows_all = every[test.rows]
        y = frames.affordance[np.ix_(rows_all, cols)].astype(np.float64)
        for label, src in grown.items():
            zs = [e[torch.from_numpy(rows_all)] for e in embeddings[label]]
            lp, lg = (t.double() for t in factors_from_z(src.model, zs))
            for how in ("chosen", "random", "fixed"):
                errs = order_errors(lp, lg, y, how, steps, np.random.default_rng(seed), list(range(len(affs))))
                rows.append({"model": label, "order": how, "seed": seed, "frames": len(y), "errors": errs})
    return rows


# -- report --------------------------------------------------------------------------------------

def curve_table(rows, names, sizes) -> list[str]:
    head = "| frames | " + " | ".join(f"CA {a} | DP {a}" for a in names) + " | CA mean | DP mean |"
    lines = [head, "|" + "---|" * (2 + 2 * len(names) + 1)]
    for n in sizes:
        cells = [str(n)]
        for a in names:
            for label in ("CA", "DP"):
                cells.append(mean_std([r["error"] for r in rows if r["model"] == label and r["affordance"] == a and r["frames"] == n]))
        for label in ("CA", "DP"):
            per_seed = {}
            for r in rows:
                if r["model"] == label and r["frames"] == n:
                    per_seed.setdefault(r["seed"], []).append(r["error"])
            cells.append(mean_std([np.mean(v) for v in per_seed.values()]))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def order_table(rows, steps) -> list[str]:
    lines = ["| model | order | " + " | ".join(f"after {s}" for s in range(steps + 1)) + " |", "|---|---|" + "---|" * (steps + 1)]
    for label in ("CA", "DP"):
        for how in ("chosen", "random", "fixed"):
            sel = [r["errors"] for r in rows if r["model"] == label and r["order"] == how]
            lines.append(f"| {label} | {how} | " + " | ".join(mean_std([e[s] for e in sel]) for s in range(steps + 1)) + " |")
    return lines


def plot(curve, order, names, sizes, steps, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for label, colour in (("CA", "tab:blue"), ("DP", "tab:orange")):
        m, s = [], []
        for n in sizes:
            per_seed = {}
            for r in curve:
                if r["model"] == label and r["frames"] == n:
                    per_seed.setdefault(r["seed"], []).append(r["error"])
            v = 100 * np.array([np.mean(x) for x in per_seed.values()])
            m.append(v.mean())
            s.append(v.std(ddof=1) if len(v) > 1 else 0.0)
        a1.errorbar(sizes, m, yerr=s, marker="o", capsize=3, color=colour, label=f"{label} (mean of {', '.join(names)})")
    a1.set_xscale("log")
    a1.set_xlabel("training frames of the new affordance")
    a1.set_ylabel("test error on new objects (%)")
    a1.set_title("A new affordance on the frozen model")
    a1.legend()
    for label, style in (("CA", "-"), ("DP", "--")):
        for how, colour in (("chosen", "tab:green"), ("random", "tab:grey"), ("fixed", "tab:purple")):
            e = 100 * np.array([r["errors"] for r in order if r["model"] == label and r["order"] == how])
            a2.errorbar(range(steps + 1), e.mean(0), yerr=e.std(0, ddof=1) if len(e) > 1 else None, linestyle=style, marker="o",
                        capsize=3, color=colour, label=f"{label}, {how}")
    a2.set_xticks(range(steps + 1))
    a2.set_xlabel("experiments made")
    a2.set_ylabel("error on the unmeasured affordances (%)")
    a2.set_title("Which experiment next (eq. 61)")
    a2.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=ROOT / "runs/default/model", help="a CA model folder (make train's CA-full)")
    ap.add_argument("--dp", type=Path, default=ROOT / "runs/default/dp/model", help="a DP model folder (one shared encoder)")
    ap.add_argument("--dataset", type=Path, default=ROOT / "datasets/new_objects", help="a recording of objects the models never saw")
    ap.add_argument("--affordances", nargs="+", default=None, help="new affordances (default: the recording's that the models lack)")
    ap.add_argument("--frames", nargs="+", type=int, default=list(FRAMES), help="training frames per draw")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="split and draw seeds")
    ap.add_argument("--order-frames", type=int, default=400, help="frames each new affordance is learned from for part 2")
    ap.add_argument("--steps", type=int, default=2, help="experiments made one after another in part 2")
    ap.add_argument("--write", type=Path, default=None, help="write the tables to this Markdown file (and a PNG beside it)")
    args = ap.parse_args()
    for p in (args.model, args.dp, args.dataset):
        if not p.exists():
            raise SystemExit(f"{p} does not exist: run `make train` first (it writes runs/default), or pass --model/--dp/--dataset")
    t0 = time.perf_counter()
    sources = {"CA": read_source(args.model), "DP": read_source(args.dp)}
    frames = read_frames(args.dataset, sources["CA"].model)
    names = args.affordances or [a for a in frames.affordance_names if a not in sources["CA"].model.config.affordances]
    if not names:
        raise SystemExit(f"{args.dataset} measures no affordance the model lacks; pass --affordances")
    embeddings = {label: embed_members(src, frames) for label, src in tqdm(sources.items(), desc="embedding", unit="model")}
    curve = learning_curve(sources, frames, embeddings, names, args.frames, args.seeds)
    n_check = 100 if 100 in args.frames else args.frames[0]
    cli = cli_check(args.model, args.dataset, names[0], n_check, args.seeds[0])
    ours = next(r["error"] for r in curve if r["model"] == "CA" and r["affordance"] == names[0] and r["frames"] == n_check
                and r["seed"] == args.seeds[0])
    if abs(cli - ours) > 0.0006:  # the command prints one decimal of a percentage
        raise SystemExit(f"the command printed test error {cli:.2%} but the benchmark measured {ours:.2%}")
    order = experiment_order(sources, frames, embeddings, names, args.order_frames, args.seeds, args.steps)
    wall = time.perf_counter() - t0
    text = report(args, sources, frames, names, curve, order, cli, ours, n_check, wall)
    print(text)
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.write.with_name(f".{args.write.name}.tmp")
        tmp.write_text(text)
        os.replace(tmp, args.write)
        raw = args.write.with_suffix(".json")
        raw.with_name(f".{raw.name}.tmp").write_text(json.dumps({"curve": curve, "order": order, "machine": machine()}, indent=1))
        os.replace(raw.with_name(f".{raw.name}.tmp"), raw)


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)


def _models_args(args) -> str:
    """The command line's model arguments where they are not the defaults (make train's models)."""
    out = ""
    for flag, value, default in (("--model", args.model, ROOT / "runs/default/model"), ("--dp", args.dp, ROOT / "runs/default/dp/model")):
        if Path(value).resolve() != default.resolve():
            out += f" {flag} {_shown(value)}"
    return out


def report(args, sources, frames, names, curve, order, cli: float, ours: float, n_check: int, wall: float) -> str:
    """The results page (Markdown; the PNG is written beside ``--write``)."""
    test_frames = sorted({r["test_frames"] for r in curve})
    kept = {n: sorted({r["kept"] for r in curve if r["model"] == "CA" and r["frames"] == n}) for n in args.frames}
    lines = [
        "# Growing a model: new affordances and the next experiment", "",
        f"`.venv/bin/python benchmarks/bench_growing.py{_models_args(args)}{' --write ' + str(args.write) if args.write else ''}`; "
        f"machine: {machine()}; "
        f"{wall / 60:.0f} min wall.", "",
        f"CA model: `{_shown(args.model)}` "
        f"({'a pool of ' + str(len(sources['CA'].members)) if sources['CA'].pooled else 'one fit'}, "
        f"{sources['CA'].model.config.learner}); DP model: `{_shown(args.dp)}`. "
        f"Recording: `{_shown(args.dataset)}` ({len(frames)} frames of "
        f"{len(np.unique(frames.object_id))} objects the models never saw), split by object 60/20/20 per seed "
        f"({', '.join(map(str, args.seeds))}); mean ± std over the seeds, in %.", "",
        "## 1. A new affordance from N frames", "",
        f"Test error of each new affordance on the held-out objects ({min(test_frames)}-{max(test_frames)} frames), learned from N "
        "frames drawn at random from the training objects' frames. CA: `python -m cap_torch.extend MODEL --new-affordance NAME "
        "--train-frames N --seed S` (CA-chain or CA-full chosen on validation); DP: the same command on the DP model (one logistic "
        "probe on its frozen embedding).", "",
        *curve_table(curve, names, args.frames), "",
        "Kept by validation (CA): " + "; ".join(f"{n}: {', '.join(k)}" for n, k in kept.items()) + ".", "",
        f"Check: the command run as a subprocess ({names[0]}, N = {n_check}, seed {args.seeds[0]}) printed test error {100 * cli:.1f}%, "
        f"the benchmark measured {100 * ours:.2f}%.", "",
    ]
    ca10 = [r["error"] for r in curve if r["model"] == "CA" and r["frames"] == min(args.frames)]
    dp100 = [r["error"] for r in curve if r["model"] == "DP" and r["frames"] == 100]
    if ca10 and dp100:
        verdict = "holds" if np.mean(ca10) < np.mean(dp100) else "does not hold"
        lines += [f"The claim \"CA with {min(args.frames)} examples beats DP with 100\": CA at {min(args.frames)} frames "
                  f"{100 * np.mean(ca10):.1f}%, DP at 100 frames {100 * np.mean(dp100):.1f}% (mean over affordances and seeds): "
                  f"{verdict}.", ""]
    lines += [
        "## 2. Which experiment next", "",
        f"The models grown with {', '.join(names)} (each from {args.order_frames} frames) on the test frames that measure every "
        f"affordance ({order[0]['frames']}-{order[-1]['frames']} frames per seed): error on the affordances not yet measured, after "
        "each experiment reveals the frame's recorded outcome. chosen: the largest expected reduction of the error on the "
        "unmeasured affordances (`cap_torch.inference.expected_gain`, greedy, unit cost); random: a random order per frame; fixed: "
        f"{', '.join(sources['CA'].model.config.affordances + tuple(names))}.", "",
        *order_table(order, args.steps), "",
    ]
    if args.write:
        png = args.write.with_suffix(".png")
        plot(curve, order, names, args.frames, args.steps, png)
        lines += [f"![learning curve and experiment order]({png.name})", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
