"""The generalization benchmark's recordings, variants and where its runs are kept."""

from __future__ import annotations

import functools
import subprocess
import sys
import time
from pathlib import Path

from cap_torch.data import load_frames

ROOT = Path(__file__).resolve().parent.parent.parent
#: Recordings: folder, sim seed, episodes (None = the preset's), extra sim overrides.
RECORDINGS = {
    "default": ("datasets/default", 0, None, []),
    "new": ("datasets/new_objects", 1, None, []),
    "shifted": ("datasets/shifted", 3, 140, ["--camera_height=0.7", "--camera_pitch_deg=50,62", "--camera_noise_std=14"]),
    "many": ("datasets/many_objects", 2, 1400, []),
}
#: Variants trained and scored on recordings of another recipe (the same seeds, so the same objects
#: and episodes): folder suffix ("" = the preset's own folder), sim overrides, and the recordings they
#: apply to (``shifted`` sets its own camera, so a camera variant shares it). The preset records the
#: bumper camera (``sim.bumper``); a variant not listed here was measured before the second camera,
#: on the front camera alone (:data:`FRONT`).
#: The recipe of the preset's own recordings: the second camera fixed low on the bumper.
PRESET = ("", [], ())
#: The oracle's recordings: the second camera turned to the approached object's foot and zoomed to its
#: true footprint (``sim.fovea``), which no robot has; the rows measured with it are the reference.
FOVEA = ("fovea", ["--bumper=false", "--fovea=true"], ("default", "new", "shifted", "many"))
RECIPES: dict[str, tuple[str, list[str], tuple[str, ...]]] = {
    # the camera pitched down to keep the approached object's foot in view to about 0.2 m
    "pitch53": ("pitch53", ["--bumper=false", "--camera_pitch_deg=48,58"], ("default", "new", "many")),
    "bumper": PRESET,
    **{name: FOVEA for name in ("fovea", "fovea1200", "lean", "fovea3600", "balance2", "offset")},
}
#: The recipe of the variants measured before the fovea camera: the front camera alone.
FRONT = ("front", ["--bumper=false"], ("default", "new", "shifted", "many"))
#: The plain CA-full CLL, the default before the auxiliary direct term and the value weights.
PLAIN = ["--model.direct_weight=0", "--fit.balance=0"]
#: The default's length before it became 2,400 steps; the rows measured then carry it.
SHORT = ["--fit.steps=1200"]
#: Variants that are further members of an ensemble of ``baseline``: the same split, the fit seeded
#: ``seed + offset`` (other initial weights, batches and augmentations), as train.py's ``members``.
MEMBER_SEED = {"member1": 1000, "member2": 2000}
#: Named changes to the [train] preset, the ablation's rows (overrides as on train.py's command line).
#: Rows measured before the direct term and the value weights became the default carry PLAIN;
#: rows measured before the default became 2,400 steps carry SHORT.
VARIANTS: dict[str, list[str]] = {
    "baseline": ["--fit.steps=2400"],
    **{name: ["--fit.steps=2400"] for name in MEMBER_SEED},
    "steps1200": SHORT,
    "plain": [*SHORT, *PLAIN],
    "no_balance": [*SHORT, "--fit.balance=0"],
    "no_direct": [*SHORT, "--model.direct_weight=0"],
    "direct3": [*SHORT, "--model.direct_weight=3"],
    "saturation15": [*SHORT, "--model.augment.saturation=0.15"],
    "pitch53": ["--fit.steps=2400"],
    "bumper": ["--fit.steps=2400"],
    "fovea": ["--fit.steps=2400"],
    "fovea1200": SHORT,
    "lean": ["--fit.steps=2400", "--model.blocks_per_stage=0"],
    "fovea3600": ["--fit.steps=3600"],
    "ema": [*SHORT, *PLAIN, "--fit.ema_decay=0.99"],
    "wd": [*SHORT, *PLAIN, "--fit.weight_decay=0.05"],
    "shallow": [*SHORT, *PLAIN, "--model.blocks_per_stage=0"],
    "long": [*PLAIN, "--fit.steps=2400"],
    "no_ema": [*SHORT, *PLAIN, "--fit.ema_decay=0"],
    "hue_any": [*SHORT, *PLAIN, "--model.augment.hue=0.5"],
    "hue_none": [*SHORT, *PLAIN, "--model.augment.hue=0"],
    "batch128": [*PLAIN, "--fit.batch_size=128", "--fit.steps=600"],
    "split80": [*SHORT, *PLAIN, "--split=0.8,0.1,0.1"],
    "embed32": [*SHORT, *PLAIN, "--model.embed_dim=32"],
}
#: The learning curve's runs: ``--curve`` trains this variant (``--curve-variant``) on fewer or
#: more objects; its 85-objects point is this variant's row. The curve measured at the previous
#: 1,200 steps (``steps1200``) is drawn beside it.
CURVE_VARIANT = "baseline"
CURVE_VARIANTS = ("baseline", "steps1200")


def curve_tag(variant: str, n: int) -> str:
    """The cache folder of ``variant`` trained on ``n`` objects per category."""
    return f"{variant}-curve{n}"


def curve_of(tag: str) -> tuple[str, int] | None:
    """``(variant, objects per category)`` of a curve run's tag, else None."""
    variant, sep, n = tag.rpartition("-curve")
    return (variant, int(n)) if sep and n.isdigit() else None
#: What a variant's rows mean in the report.
LABELS = {
    "baseline": "one fit of the previous default preset, the front camera alone (`sim.fovea=false`; 1,000-episode recording, hue turns up to 0.05, "
                "EMA, calibrated with the affordance evidence fusion, the auxiliary direct term and the value weights, 2,400 steps)",
    "pitch53": "as `baseline` on recordings whose camera is pitched 48-58 degrees down instead of 32-46 (same sim seeds: same objects and "
               "episodes), which keeps the approached object's foot in view to about 0.2 m instead of 0.5 m",
    "bumper": "one fit of the default preset: as `baseline` on recordings with a second camera fixed low on the chassis' front face "
              "(`sim.bumper`: 0.3 m above the floor, pitched 30 degrees down, a 70-degree view; same sim seeds: same objects and episodes), "
              "looking at the floor just ahead, where the approached object's foot stays in view as the robot closes in; its 64-pixel image "
              "beside the front one's and a trunk of its own in the encoder, 2,400 training steps; the main job's CA-full is one such fit",
    "fovea1200": "a previous default preset, before the rig rule: as `baseline` on recordings with the fovea camera (`sim.fovea`), 1,200 training "
                 "steps, the FLOPs of one `baseline` fit (the fovea's trunk doubles those of a step)",
    "fovea": "the oracle reference, the default preset before the rig rule: as `baseline` on recordings with the fovea camera (no robot has it: "
             "it is aimed and zoomed with the object's true pose and size), 2,400 training steps, twice the FLOPs of a `baseline` fit (the fovea "
             "camera, `sim.fovea`: at the front camera's place, turned to the approached object's foot, its field of view spanning the "
             "footprint; same sim seeds: same objects and episodes; its 64-pixel image beside the front one's and a trunk of its own in the "
             "encoder)",
    "lean": "as `fovea` without the stride-1 block after each stride-2 one in the encoder's trunks (`model.blocks_per_stage=0`): 2.5 GFLOP per "
            "64-frame training step against 8.4, a step 1.2-1.9x faster on one thread (`benchmarks/bench_train.py --threads 1`, ABAB) and a fit "
            "524-532 s against 843-853 s for `balance2`'s, which has the preset's FLOPs (three fits at once on 2 cores); worse on every figure "
            "on `new` (object group 0.4 -> 4.3%, bolted boxes 20, 33 and 28 of 35 wrong against 0, 6 and 1), so the preset keeps the block: the "
            "FLOPs it costs are what carry the exceptions",
    "fovea3600": "as `fovea` with 3,600 training steps, 1.5x the FLOPs (fits 1,314-1,352 s against 843-853 s for the preset's FLOPs, three at once "
                 "on 2 cores): CA-full's object group error 0.4 -> 0.3% (3, 5 and 1 of 1,000 new objects wrong), DP's 0.7 -> 0.6% (2, 7 and 8); both "
                 "gain less than the seed spread and CA-full stays level with DP on objects (ahead on frames, every seed), so the preset keeps 2,400 "
                 "steps",
    "balance2": "as `fovea` with each affordance's rare value within a category weighed by its rate to the power -2 instead of -1 (`fit.balance=2`: "
                "the rare value outweighs the common one in total, where 1 makes them equal); no gain (object group 0.4 -> 0.7%: the bolted boxes "
                "0, 4 and 1 of 35 wrong against 0, 6 and 1, but 6, 3 and 3 rule-following objects against 2, 2 and 0), so `fit.balance` stays "
                "within 0..1: commit 321bb8b measures it again with `--variants balance2`",
    "offset": "as `fovea` with CA-full's classifiers as offsets on the direct term's shared ones (`model.direct_offset`: logit = (d_k + w_ck) . z "
              "+ e_k + b_ck, so a cue learned across categories reaches each category's prediction); no better than `fovea` beyond the seed "
              "spread on any figure (frame and object group slightly worse, the bolted boxes 1, 3 and 0 of 35 against 0, 6 and 1), so its option "
              "is not in the models: commit 6dc9201 measures it again with `--variants offset`",
    "member1": "as `baseline` on the same split, the fit seeded `seed + 1000`: the second member of the previous main job's CA-full pool",
    "member2": "as `baseline` on the same split, the fit seeded `seed + 2000`: a third member",
    "steps1200": "the previous default: as `baseline` with 1,200 training steps; the rows below it are measured at 1,200 steps too, except `long` "
                 "and `batch128`",
    "plain": "as `steps1200` without the direct term and the value weights (the plain CA-full CLL, the default before those)",
    "no_balance": "as `steps1200` without the value weights (`fit.balance=0`)",
    "no_direct": "as `steps1200` without the direct term (`model.direct_weight=0`)",
    "direct3": "as `steps1200` with the direct term weighted 3",
    "saturation15": "as `steps1200` with saturation changed by up to 15% instead of 50%",
    "mil": "as `baseline` trained on tracks as bags (attention-based multiple-instance learning: each batch 8 tracks x 8 "
           "frames, a bag term of weight 1 on the attention-pooled log-odds, the attention also weighing a track's frames "
           "when fused); worse on every figure (the learned attention came out nearly flat, and 8 objects per batch feed "
           "BatchNorm), so its options are not in the models: commit cbbf0ee measures it again with `--variants mil`",
}
#: Each run's figures (JSON, versioned beside the page) and its calibrated model (not versioned).
CACHE = ROOT / "docs" / "results" / "generalization_runs"
MODELS = ROOT / "results" / "generalization"
ENSEMBLE = CACHE / "ensemble.json"
#: Training frames the exceptions are counted on (a fixed random subset per seed).
EXCEPTION_FRAMES = 4096
#: The frame- and object-level targets the main job aims at (CA-full on new objects).
TARGETS = {"frame-average": 0.03, "frame-group": 0.08, "object-group": 0.03}


def recording(name: str, preset: str = "default", variant: str = "") -> Path:
    """The folder of recording ``name``, recorded first when missing (``variant``: in that
    variant's recipe, :data:`RECIPES`, instead of the preset's)."""
    folder, seed, episodes, extra = RECORDINGS[name]
    suffix, sim, names = RECIPES.get(variant, FRONT)
    if name in names:
        folder, extra = f"{folder}_{suffix}", [*extra, *sim]
    root = ROOT / folder
    while not (root / "meta" / "info.json").is_file() and (root.parent / f".{root.name}.chunks").is_dir():
        time.sleep(10)  # another benchmark process is recording it
    if not (root / "meta" / "info.json").is_file():
        cmd = [sys.executable, "-m", "cap_torch.sim", "record", "--config", preset, "--out", str(root), "--seed", str(seed),
               "--workers", "2", "--quiet", *(["--episodes", str(episodes)] if episodes else []), *extra]
        print("recording: " + " ".join(cmd[1:]), file=sys.stderr)
        subprocess.run(cmd, check=True)
    return root


@functools.cache
def labelled(root: Path):
    """The labelled frames of a recording (read once per process: runs share them, none edits them)."""
    frames = load_frames(root)
    return frames.subset(frames.labelled)
