"""The model card (``README.md`` in a model folder, the Hugging Face convention): the lines that
every kind's section on its extension shares, the first card of a folder that had none, and the
command's one-line summary of a new affordance or category."""

from __future__ import annotations

import datetime
import math
from pathlib import Path

from cap_torch.data import dataset_identity


def percent(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.1f}%"


def now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")


def command_line(flag: str, name: str, source: Path, dataset: Path, seed: int, extra: str = "") -> str:
    """The section's line naming the command that grew it (every section's
    ``card_section(record, index, source, dataset, seed)`` has these)."""
    return f"- Command: `python -m cap_torch.extend {source} {flag} {name} --dataset {dataset}{extra} --seed {seed}` ({now()})"


def dataset_line(dataset: Path) -> str:
    """The section's line naming the dataset it read by its fingerprint (:func:`cap_torch.data.dataset_identity`)."""
    i = dataset_identity(dataset)
    return f"- Dataset: `{i['path']}` (sha256 `{i['sha256'][:16]}`, {i['frames']} frames)"


def learner_table(record: dict, *, recognised: bool = False) -> list[str]:
    """The test figures of each candidate learner of a new affordance or category (Markdown)."""
    lines = ["", "Test figures on held-out objects:", "", "| learner | frames | error | log loss |" + (" recognised |" if recognised else ""),
             "|---|---|---|---|" + ("---|" if recognised else "")]
    for kind, t in record["test"].items():
        mark = " (kept)" if kind == record["learner"] else ""
        nll = "-" if not math.isfinite(t["nll"]) else f"{t['nll']:.3f}"
        row = f"| {kind}{mark} | {t['frames']} | {percent(t['error'])} | {nll} |"
        lines.append(row + (f" {percent(t['recognised'])} |" if recognised else ""))
    return lines


def no_test_line(record: dict) -> list[str]:
    return [] if record["frames"]["test"] else ["", "No object was left for a test split: record more objects for test figures."]


def learner_summary(record: dict) -> str:
    """The command's line on a new affordance or category: the learner kept and its test error."""
    kept = record["test"][record["learner"]]
    return (f"{record['kind']} {record['name']!r}: {record['learner']} kept; test error {percent(kept['error'])} on "
            f"{kept['frames']} held-out frames")


def first_card(model) -> str:
    """The card of a folder that had none: what the model predicts from what frames."""
    c = model.config
    views = " (front and second camera side by side)" if c.second_view else ""
    return (f"# cap_torch {c.learner} model\n\nAffordances: {', '.join(c.affordances)}. Categories: {', '.join(c.categories)}. "
            f"Frames: {c.input_size[1]}x{c.input_size[0]} RGB{views}. Load with `cap_torch.load_pretrained(folder)`.\n\n")
