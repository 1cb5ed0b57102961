"""Grow a trained model from the command line: a new affordance on its frozen categorisation
(section 6.6), a new category (section 8.2.3), a continuous affordance (section 8.2.2) or an
adaptation to a changed appearance (section 8.2.3), written as a new model folder.

    python -m cap_torch.extend runs/default/model --new-affordance magnetic --dataset datasets/magnetic --out runs/magnetic/model
    python -m cap_torch.extend runs/default/model --new-category robot --dataset datasets/robots --out runs/robot/model
    python -m cap_torch.extend runs/default/model --continuous push_force --dataset datasets/new_objects --out runs/force/model
    python -m cap_torch.extend runs/default/model --adapt winter --dataset datasets/winter --train-frames 50 --out runs/winter/model

The frames of ``--dataset`` are split by object into training, validation and test parts
(60/20/20, ``--seed``); each kind (:mod:`cap_torch.extend.growth`) learns from them as its module
says. The new folder holds every part of the source (:mod:`cap_torch.extend.folder`): the model
(a pool stays a pool), its continuous affordances, its ONNX export when the source had one, the
source's model card ``README.md`` with a section appended (what was learned, from which dataset
and how many frames, and the test figures on held-out objects) and the card's picture
``predictions.png``; a kind that cannot carry a part refuses in one line. The folder is written
next to ``--out`` and renamed into place, so a failure leaves nothing; ``--out`` must not exist.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cap_torch.errors import CapError, run_cli
from cap_torch.extend.folder import write
from cap_torch.extend.growth import GROWTH
from cap_torch.extend.source import Spec, read_frames, read_source


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m cap_torch.extend", description=__doc__.split("\n\n")[0])
    ap.add_argument("model", help="model folder (one fit, or a pool's ensemble.json + members), e.g. runs/default/model")
    what = ap.add_mutually_exclusive_group(required=True)
    what.add_argument("--new-affordance", metavar="NAME", help="learn this affordance of the dataset on the frozen categorisation")
    what.add_argument("--new-category", metavar="NAME", help="add this category of the dataset, leaving the others untouched")
    what.add_argument("--continuous", metavar="NAME", help="learn this continuous affordance of the dataset (eq. 87; any learner)")
    what.add_argument("--adapt", metavar="NAME", help="adapt the categories' appearance to the dataset's condition NAME (e.g. winter)")
    ap.add_argument("--dataset", required=True, help="LeRobot dataset folder with frames that measure NAME (or are labelled NAME)")
    ap.add_argument("--out", required=True, help="the new model folder (must not exist)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the split of the dataset's objects (default 0)")
    ap.add_argument("--train-frames", type=int, default=None, metavar="N",
                    help="learn from N frames of the training objects drawn at random by --seed: with --new-affordance "
                         "(default: all of them; e.g. for a learning curve) or --adapt (category-labelled frames of the new "
                         "condition, default 50)")
    return ap


def main(argv: Sequence[str] | None = None) -> None:
    args = parser().parse_args(argv)
    out = Path(args.out)
    if args.seed < 0:
        raise CapError(f"--seed={args.seed} must be 0 or more (it seeds the split of the dataset's objects)")
    if out.exists() or out.is_symlink():
        raise CapError(f"--out {out} already exists; choose a new folder (the source model is never overwritten)")
    option = next(k for k in GROWTH if getattr(args, k) is not None)
    if args.train_frames is not None and option not in ("new_affordance", "adapt"):
        raise CapError("--train-frames draws the frames of a new affordance or an adaptation; --new-category and --continuous "
                       "learn from all their frames")
    kind, spec = GROWTH[option], Spec(getattr(args, option), Path(args.dataset), args.seed, args.train_frames)
    source = read_source(args.model)
    kind.check(source, spec)
    frames = read_frames(spec.dataset, source.model)
    model, record = kind.grow(source, frames, spec)
    section = kind.card_section(record, len(source.extensions) + 1, source.path, spec.dataset, spec.seed)
    rng = np.random.default_rng(spec.seed)
    write(source, model, record, section, out, spec, frames.images[np.sort(rng.permutation(len(frames))[:32])])
    print(kind.summary(record))
    print(f"model:      {out} (card: {out / 'README.md'})")


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
