"""Train the CA-full model (and the DP and CA-chain baselines) on a recorded dataset.

    python train.py --config default                 # the main job
    python train.py --config smoke                   # seconds
    python train.py --dataset=datasets/big --fit.steps=3000 --model.embed_dim=32

Steps: 1. read the config; 2. load the dataset and split it by object; 3. for every learner,
train (resuming from runs/NAME/.../checkpoints/last when present; ``jobs`` fits at once in
worker processes, or on a Dask cluster with ``--executor=dask``; a learner named in ``members``
is a pool of that many fits), keep the
selected model and score it on the test split; 4. write eval.json / eval.md and print the
comparison.
Outputs: runs/NAME/{model (safetensors + model.onnx, card README.md + predictions.png), checkpoints/last, tb/, eval.json, eval.md}; baselines under
runs/NAME/<learner>/. A pooled learner's fits are under <its folder>/members/member<m>/, and its
model/ holds the pool (read it with ``cap_torch.models.load_pretrained``). One process at a time writes a run folder (a second fails at once, naming
the first's PID), and a checkpoint resumes only the same run: same settings, same dataset
content, same split (:func:`run_identity`). A missing dataset is recorded first with
``--record-missing`` (the preset's ``[sim]`` table); without it the error gives the command.

Under ``torchrun --nproc_per_node N train.py ...`` or ``accelerate launch --multi_gpu
--num_processes N train.py ...`` every fit is data-parallel over the N processes, one after another
(``fit.batch_size`` frames per step in all, a multiple of N; ``jobs`` is 1): rank 0 holds the
run folder, writes every file and prints, the others train with it
(:mod:`cap_torch.models.distributed`).
"""

from __future__ import annotations

import os

# Threads waiting for work sleep instead of spinning: on a machine whose cores are busy with
# other jobs, spinning threads made every step several times slower. Set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import contextlib
import dataclasses
import json
import math
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cap_torch.atomic import write_text_atomic
from cap_torch.config import load_config, to_dict
from cap_torch.datasets import record_if_missing
from cap_torch.errors import CapError, run_cli
from cap_torch.locks import exclusive
from cap_torch.model_card import write_card
from cap_torch.models import JobConfig
from cap_torch.models.distributed import World, check_batch, launched
from cap_torch.models.distributed import current as current_world
from cap_torch.models.frames import frame_tensors
from cap_torch.models.learners import FitWorkerDied, train_learners
from cap_torch.models.training import score as score_frames


def parse(argv: Sequence[str] | None) -> tuple[JobConfig, argparse.Namespace]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="Any config key may be overridden: --key=value")
    ap.add_argument("--config", default="default", help="preset in configs/ (default: default)")
    ap.add_argument("--record-missing", action="store_true", help="record the dataset first when it does not exist (the preset's [sim] table)")
    args, overrides = ap.parse_known_args(argv)
    return load_config(JobConfig, "train", args.config, overrides, refused=REFUSED), args


#: Keys of [train] that would load and change nothing: each fit sets them itself.
REFUSED = {
    "model.learner": "train.py trains each of [train] learners in turn: choose them with --learners=ca_full,dp",
    "model.second_view": "it is derived from the dataset's cameras: record the dataset with or without sim.bumper",
    **{f"model.{k}": "growing writes it (python -m cap_torch.extend), training starts from none"
       for k in ("grown_affordances", "conditions", "condition_gaussians")},
}


def ensure_dataset(cfg: JobConfig, preset: str, record_missing: bool) -> Path:
    """The dataset folder, recorded first (as ``python -m cap_torch.experiments`` does) when it
    is missing and ``record_missing``; otherwise a missing one is an error giving the command."""
    from cap_torch.data import check_dataset_root, record_command
    from cap_torch.sim.config import SimConfig

    root = Path(cfg.dataset)
    if not root.exists():
        if not record_missing:
            raise CapError(f"no dataset at {root}; record it with `{record_command(root, preset)}`, "
                           "or rerun this command with --record-missing (`make dataset` records the default one)")
        episodes = load_config(SimConfig, "sim", preset).episodes
        record_if_missing(root, preset, episodes)
    return check_dataset_root(root)


def run_identity(cfg: JobConfig) -> dict:
    """What a checkpoint must share with this run to be resumed: the dataset's path and content
    fingerprint and the split; ``fit`` compares it with the one stored in ``checkpoints/last``."""
    from cap_torch.data import dataset_identity

    ds = dataset_identity(cfg.dataset)
    return {"dataset": ds["path"], "dataset_repo_id": ds["repo_id"], "cameras": ds["cameras"], "dataset_frames": ds["frames"],
            "dataset_episodes": ds["episodes"],
            "dataset_sha256": ds["sha256"], "split": list(cfg.split), "split_seed": cfg.split_seed,
            "max_train_frames": cfg.max_train_frames}


def load_splits(cfg: JobConfig):
    """Train / validation / test :class:`Frames`, disjoint in object instances."""
    from cap_torch.data import load_frames, split_by_object

    frames = load_frames(cfg.dataset)
    # Frames recorded far from the experiment spot carry no label and often show the object
    # small or not at all; like the seed's image sets, every split holds only labelled frames.
    frames = frames.subset(frames.labelled)
    train, val, test = split_by_object(frames, cfg.split, seed=cfg.split_seed)
    if cfg.max_train_frames and len(train) > cfg.max_train_frames:
        train = train.subset(balanced_subset(train.gt_category, cfg.max_train_frames, cfg.split_seed))
    if len(train) == 0:
        raise CapError(f"the split {list(cfg.split)} left no training frames in {cfg.dataset}; record more objects")
    return train, val, test


def balanced_subset(category: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` frame indices spread evenly over the categories."""
    rng = np.random.default_rng(seed)
    cats = np.unique(category)
    per = [rng.permutation(np.flatnonzero(category == c)) for c in cats]
    take = [p[: n // len(cats) + (i < n % len(cats))] for i, p in enumerate(per)]
    return np.sort(np.concatenate(take))


def score(model, test, cfg: JobConfig) -> dict[str, float]:
    """Frame- and object-level test errors and ECE (:func:`cap_torch.models.training.score`)."""
    return score_frames(model, frame_tensors(test, model.config), batch_size=cfg.fit.eval_batch_size)


def score_rules(model, train, test, cfg: JobConfig) -> dict:
    """The test errors per rule-breaking variant and by distance to the object
    (:func:`cap_torch.models.scoring.rule_breakdown`; the category rules of the training frames)."""
    from cap_torch.models.scoring import rule_breakdown, training_rule
    from cap_torch.rules import camera_distance

    rule = training_rule(model.config, frame_tensors(train, model.config))
    return rule_breakdown(model, frame_tensors(test, model.config), rule, distance=camera_distance(test.state),
                          batch_size=cfg.fit.eval_batch_size)


def rules_tables(results: dict[str, dict]) -> str:
    """Markdown: each learner's test errors per rule-breaking variant, then by distance band."""
    learners = list(results)
    rules = {name: r["rules"] for name, r in results.items()}
    first = rules[learners[0]]

    def pct(v: float) -> str:
        return "-" if not math.isfinite(v) else f"{100 * v:.1f}%"

    head = "| variant | frames | objects | " + " | ".join(f"{n} frame | {n} object" for n in learners) + " |"
    lines = ["## Objects that break their category's rule", "",
             "Error of each frame's affordance set and of each object's fused set, on the variants the",
             "test objects break their category's rule with (the rule: each category's majority",
             "affordances on the training frames).", "", head, "|---" * (3 + 2 * len(learners)) + "|"]
    for v, row in first["variants"].items():
        cells = [f"{pct(rules[n]['variants'][v]['frame_error'])} | {pct(rules[n]['variants'][v]['object_error'])}" for n in learners]
        lines.append(f"| {v} | {row['frames']} | {row['objects']} | " + " | ".join(cells) + " |")
    lines += ["", "By distance of the camera to the object: frame set error and the share of rule-breaking",
              "(frame, affordance) pairs predicted wrong.", "",
              "| distance | frames | " + " | ".join(f"{n} frame | {n} rule-breaking" for n in learners) + " |",
              "|---" * (2 + 2 * len(learners)) + "|"]
    for band, row in first["distance"].items():
        cells = [f"{pct(rules[n]['distance'][band]['frame_error'])} | {pct(rules[n]['distance'][band]['exception_error'])}"
                 for n in learners]
        lines.append(f"| {band} | {row['frames']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_table(results: dict[str, dict], affordances: Sequence[str]) -> str:
    cols = [*[f"error/{a}" for a in affordances], "error/average", "error/group", "error/category",
            "object/error/group", "object/error/category", "ece"]
    head = [c.replace("object/error/", "object ").replace("error/", "") for c in cols]
    lines = ["| learner | " + " | ".join(head) + " |", "|---" * (len(cols) + 1) + "|"]
    for learner, r in results.items():
        cells = []
        for c in cols:
            v = r["test"].get(c, math.nan)
            cells.append("-" if not math.isfinite(v) else (f"{v:.3f}" if c == "ece" else f"{100 * v:.1f}%"))
        name = learner if r.get("members", 1) == 1 else f"{learner} ({r['members']} fits pooled)"
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rerun_command(argv: Sequence[str] | None) -> str:
    """This command again, resuming: ``python train.py ARGS --resume=true``."""
    args = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("--resume")]
    return shlex.join(["python", "train.py", *args, "--resume=true"])


#: The longest run name: its lock file ``.NAME.lock`` must fit the file system's 255 bytes.
MAX_NAME_BYTES = 200


def check_run_folder(cfg: JobConfig) -> Path:
    """``out_dir/name``, refused in one line when it cannot be a run folder (a name too long for
    its lock file, an ``out_dir`` that is a file)."""
    if len(cfg.name.encode()) > MAX_NAME_BYTES:
        raise CapError(f"--name is {len(cfg.name.encode())} bytes long; a run name may have at most {MAX_NAME_BYTES} "
                       "(the file system allows 255 for its lock file .NAME.lock)")
    for folder in (cfg.out_dir, *cfg.out_dir.parents):
        if folder.exists() and not folder.is_dir():
            raise CapError(f"--out_dir={cfg.out_dir}: {folder} is a file, not a folder; choose another --out_dir")
    return cfg.out_dir / cfg.name


def one_fit_at_a_time(cfg: JobConfig, world: World) -> JobConfig:
    """Under a distributed launch every fit is data-parallel over the world, so the fits run
    one after another (``jobs`` = 1, said once) and the batch must split over the ranks."""
    if world.size == 1:
        return cfg
    check_batch(cfg.fit.batch_size, world)
    if cfg.jobs > 1 or cfg.executor != "local":
        if world.is_main:
            print(f"note: jobs={cfg.jobs}, executor={cfg.executor} is set to jobs=1, executor=local: under this launch of "
                  f"{world.size} processes each fit is trained by all of them, one fit after another", file=sys.stderr)
        cfg = dataclasses.replace(cfg, jobs=1, executor="local")
    return cfg


def main(argv: Sequence[str] | None = None) -> None:
    # 1. config
    cfg, args = parse(argv)
    run_dir = check_run_folder(cfg)
    with launched(cfg.fit.device) as world, contextlib.ExitStack() as held:
        cfg = one_fit_at_a_time(cfg, world)
        world.agree_settings(launch_settings(cfg))
        if world.size > 1 and args.record_missing and not Path(cfg.dataset).exists():
            from cap_torch.data import record_command

            raise CapError(f"--record-missing records in one process, not under a distributed launch; record the dataset "
                           f"first with `{record_command(Path(cfg.dataset), args.config)}`, then launch the training")
        ensure_dataset(cfg, args.config, args.record_missing)

        def hold() -> None:  # rank 0 holds the run folder for the world
            held.enter_context(exclusive(run_dir, "train.py run", "wait for it to finish or choose another --name"))

        world.first(hold)
        try:
            run(cfg, run_dir)
        except FitWorkerDied as exc:
            raise CapError(f"{exc}: `{rerun_command(argv)}`") from None


def launch_settings(cfg: JobConfig) -> dict[str, object]:
    """Every setting the processes of a launch must share, as dotted keys (the dataset's and the
    output's paths may differ between machines: the dataset is compared by its content)."""
    out: dict[str, object] = {}

    def walk(prefix: str, value) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}{k}.", v)
        else:
            out[prefix[:-1]] = value

    walk("", {k: v for k, v in to_dict(cfg).items() if k not in ("dataset", "out_dir")})
    return out


def check_new_or_resumed(cfg: JobConfig, run_dir: Path) -> None:
    """Refuse to start a new run (``--resume=false``) in a folder that holds one."""
    if run_dir.exists() and not cfg.resume and any(run_dir.iterdir()):
        raise CapError(f"{run_dir} already holds a run; pass --resume=true to continue it or choose another --name")


def run(cfg: JobConfig, run_dir: Path) -> None:
    """Steps 2-4, with ``run_dir`` held by this process (by rank 0 under a distributed launch,
    which alone writes and prints; every rank trains)."""
    world = current_world()
    world.first(lambda: check_new_or_resumed(cfg, run_dir))
    # 2. data
    identity = run_identity(cfg)
    world.agree(identity["dataset_sha256"], f"dataset at {cfg.dataset} (sha256)")
    train, val, test = load_splits(cfg)
    if len(test) == 0:
        if world.is_main:
            print("warning: the test split is empty; scoring on the validation split", file=sys.stderr)
        test = val
    if world.is_main:
        print(f"dataset {cfg.dataset}: {len(train)} train / {len(val)} val / {len(test)} test frames")
    # 3. every learner on the same split (under a distributed launch, results come to rank 0 only)
    results: dict[str, dict] = {}
    for r in train_learners(cfg, train, val, run_dir, identity):
        frames_seen = len(r.seconds) * cfg.fit.steps * min(cfg.fit.batch_size, len(train))
        seconds = sum(r.seconds)
        results[r.learner] = {
            "test": score(r.model, test, cfg),
            "rules": score_rules(r.model, train, test, cfg),
            "model": str(r.model_dir),
            "members": len(r.histories),
            "seconds": seconds,  # every fit's clock, summed: the training cost
            "train_frames_per_s": frames_seen / seconds if seconds > 0 and r.histories[0] else None,
            "history": r.histories[0],
            **({"member_histories": r.histories[1:], "member_seconds": r.seconds} if len(r.histories) > 1 else {}),
        }
        fps = results[r.learner]["train_frames_per_s"]
        fits = f"{len(r.seconds)} fits pooled, " if len(r.seconds) > 1 else ""
        print(f"{r.learner}: trained in {seconds:.1f}s ({fits}{fps or 0:.0f} frames/s), "
              f"test average error {100 * results[r.learner]['test']['error/average']:.1f}%")
    if not world.is_main:
        return
    results = {learner: results[learner] for learner in cfg.learners}  # workers finish in any order
    # 4. report
    table = markdown_table(results, cfg.model.affordances)
    run_dir.mkdir(parents=True, exist_ok=True)
    payload = {"config": to_dict(cfg), "identity": identity, "n_frames": {"train": len(train), "val": len(val), "test": len(test)}, "results": results}
    write_text_atomic(run_dir / "eval.json", json.dumps(payload, indent=2, default=float))
    write_text_atomic(run_dir / "eval.md", f"# Test error, run {cfg.name}\n\n{table}\n\n{rules_tables(results)}\n")
    card = write_card(results[cfg.learners[0]]["model"], cfg=cfg, identity=identity, n_frames=payload["n_frames"], table=table,
                      test=test, train=train)
    print("\n" + table + "\n")
    print(f"model:       {results[cfg.learners[0]]['model']}")
    print(f"logs:        {run_dir / 'tb'}  (tensorboard --logdir {run_dir / 'tb'})")
    print(f"evaluation:  {run_dir / 'eval.json'}, {run_dir / 'eval.md'}")
    print(f"model card:  {card}")


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
