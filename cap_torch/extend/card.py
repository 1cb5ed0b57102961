"""The model card (``README.md`` in a model folder, the Hugging Face convention): one section
per extension written by ``python -m cap_torch.extend``."""

from __future__ import annotations

import datetime
import math
from pathlib import Path


def percent(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.1f}%"


def card_section(record: dict, index: int, source: Path, dataset: Path, identity: dict, seed: int) -> str:
    """The model card's section on one extension (Markdown)."""
    r, f = record, record["frames"]
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    if r["kind"] == "adaptation":
        from cap_torch.extend.adapt import card_section as adaptation_section

        return adaptation_section(record, index, source, dataset, identity, seed, when)
    flag = "--new-affordance" if r["kind"] == "new affordance" else "--new-category"
    lines = [f"## Extension {index}: {r['kind']} `{r['name']}`", "",
             f"- Command: `python -m cap_torch.extend {source} {flag} {r['name']} --dataset {dataset} --seed {seed}"
             + (f" --train-frames {f['train_draw']}" if f.get("train_draw") else "") + f"` ({when})",
             f"- Dataset: `{identity['path']}` (sha256 `{identity['sha256'][:16]}`, {identity['frames']} frames)"]
    if r["kind"] == "new affordance":
        lines += [f"- Frames that measure `{r['name']}`: {f['measuring']} frames of {f['objects']} objects, split by object into "
                  f"{f['train']} training / {f['val']} validation / {f['test']} test frames",
                  "- Learned on the frozen categorisation (section 6.6): the encoder, the category mixtures and the "
                  "other affordances are unchanged and predict exactly as before"]
        if f.get("train_draw"):
            lines += [f"- Learned from {f['train']} frames drawn at random from the training objects' frames"]
        if r["learner"] == "probe":
            lines += ["- Learned as one logistic classifier on the frozen encoder's embedding (a DP model has no categories)"]
        else:
            cls = ", ".join(r["classifier_categories"]) or "none"
            lines += [f"- Kept: {r['learner']} (chosen on validation among {', '.join(r['candidates'])}); "
                      f"categories with a classifier: {cls}"]
            lines += ["- P(" + r["name"] + " = 1 | c): " + ", ".join(f"{c} {p:.2f}" for c, p in r["p_given_category"].items())]
    else:
        lines += [f"- Frames labelled `{r['name']}`: {f['labelled']} frames of {f['objects']} objects, split by object into "
                  f"{f['train']} training / {f['val']} validation / {f['test']} test frames",
                  "- The other categories' mixtures, priors (up to the renormalisation) and affordance heads are unchanged",
                  f"- Kept: {r['learner']} heads (chosen on validation among {', '.join(r['candidates'])})",
                  f"- P(a = 1 | {r['name']}) where constant: " + ", ".join(f"{a} {p:.2f}" for a, p in r["p_given_category"].items())]
    lines += ["", "Test figures on held-out objects:", "", "| learner | frames | error | log loss |"
              + (" recognised |" if r["kind"] == "new category" else ""), "|---|---|---|---|" + ("---|" if r["kind"] == "new category" else "")]
    for kind, t in r["test"].items():
        mark = " (kept)" if kind == r["learner"] else ""
        nll = "-" if not math.isfinite(t["nll"]) else f"{t['nll']:.3f}"
        row = f"| {kind}{mark} | {t['frames']} | {percent(t['error'])} | {nll} |"
        if r["kind"] == "new category":
            row += f" {percent(t['recognised'])} |"
        lines.append(row)
    if r["kind"] == "new category":
        k = r["old_categories_recognised"]
        if k:
            lines += ["", f"Frames of the old categories in the dataset ({k['frames']}) recognised as their category: "
                      f"{percent(k['before'])} before, {percent(k['after'])} after."]
        o = r["out_of_distribution_rate"]
        if o:
            lines += [f"Test frames of `{r['name']}` flagged out of distribution: {percent(o['before'])} before, {percent(o['after'])} after."]
    if not f["test"]:
        lines += ["", "No object was left for a test split: record more objects for test figures."]
    return "\n".join(lines) + "\n"


def first_card(model) -> str:
    c = model.config
    return (f"# cap_torch {c.learner} model\n\nAffordances: {', '.join(c.affordances)}. Categories: {', '.join(c.categories)}. "
            f"Frames: {c.input_size[1]}x{c.input_size[0]} RGB{' (front and second camera side by side)' if c.second_view else ''}. Load with `cap_torch.load_pretrained(folder)`.\n\n")
