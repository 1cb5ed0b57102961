"""The first model card of a trained model: ``README.md`` in its folder (the Hugging Face
convention: YAML front matter, then Markdown) and ``predictions.png``, the model's predictions
on test frames.

``train.py`` writes both into the run's model folder once the model is scored; ``python -m
cap_torch.extend`` copies them into the folder it writes and appends a section per extension
(:mod:`cap_torch.extend.card`), so the card ends with the model's growth.

The picture shows about a dozen test frames spread over the categories, objects that break
their category's rule among them where the test split has any (:mod:`cap_torch.rules`), each
with its true affordances, p(a = 1 | x) (eq. 60), the category posterior's largest entries and
the out-of-distribution flag.
"""

from __future__ import annotations

import io
import json
import shlex
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from cap_torch import schema
from cap_torch.atomic import write_bytes_atomic, write_text_atomic

#: The picture's file name in the model folder; ``python -m cap_torch.extend`` copies it along.
FIGURE = "predictions.png"
#: Frames shown, columns of the grid, and the category posterior's entries per frame.
N_FRAMES, COLUMNS, TOP = 12, 4, 3
#: A tile's width, its frame's side, a text line, the margins (inches) and the resolution.
TILE_W, FRAME_IN, LINE_IN, PAD_IN, DPI = 2.9, 2.2, 0.17, 0.12, 100
INK, GREY, WRONG, FLAG = "#1b1b1b", "#5f5f5f", "#c62828", "#e65100"
LEARNERS = {
    "ca_full": "CA-full: a category posterior p(c | x) from one Gaussian mixture per category on the "
               "encoder's embedding, and per category a logistic classifier of each affordance on the embedding",
    "ca_chain": "CA-chain: a category posterior p(c | x) from one Gaussian mixture per category on the "
                "encoder's embedding, and per category a constant P(a | c) for each affordance",
    "dp": "DP (direct perception): a logistic classifier of each affordance on the encoder's embedding, no categories",
}


def pick_frames(category, object_id, odd, *, n: int = N_FRAMES, seed: int = 0) -> np.ndarray:
    """Indices of ``min(n, F)`` frames, ordered by category then object, spread over the
    categories: each category shows its objects in turn (first one that breaks its rule, where
    ``odd (F,)`` marks such frames, then one that follows it, then the others), one frame per
    object until every object has one. ``category (F,)`` and ``object_id (F,)`` per frame."""
    cat, obj, odd = np.asarray(category), np.asarray(object_id), np.asarray(odd, dtype=bool)
    rng = np.random.default_rng(seed)
    keyed = []  # (frame's rank in its object, object's rank in its category, category, frame)
    for slot, c in enumerate(np.unique(cat)):
        objects = rng.permutation(np.unique(obj[cat == c])).tolist()
        breakers = [o for o in objects if odd[(obj == o) & (cat == c)].any()]
        first = breakers[:1] + [o for o in objects if o not in breakers][:1]
        for r, o in enumerate(first + [o for o in objects if o not in first]):
            for p, f in enumerate(rng.permutation(np.flatnonzero((obj == o) & (cat == c)))):
                keyed.append((p, r, slot, int(f)))
    keyed.sort()
    chosen = sorted(keyed[:n], key=lambda k: (k[2], k[1], k[0]))
    return np.array([f for *_, f in chosen], dtype=np.int64)


def _lines(k: int, has_categories: bool) -> int:
    """Text lines of a tile: two above the frame; below it a header, one per affordance and,
    with categories, the posterior's heading, its entries and the flag."""
    return 3 + k + ((2 + TOP) if has_categories else 0)


def figure_inches(n: int, k: int, has_categories: bool = True) -> tuple[float, float]:
    """The picture's size (inches) for ``n`` frames of a model with ``k`` affordances."""
    rows = max(1, -(-n // COLUMNS))
    return COLUMNS * TILE_W, rows * (FRAME_IN + LINE_IN * _lines(k, has_categories) + 3 * PAD_IN)


def predictions_figure(model, frames, path: str | Path, *, reference=None, n: int = N_FRAMES, seed: int = 0) -> Path:
    """Draw ``model``'s predictions on about ``n`` of ``frames`` (:func:`pick_frames`) to the
    PNG ``path``, written atomically. A category's rule is its majority affordances on
    ``reference`` (the training frames; ``frames`` when None). Each tile shows the frame, its
    true category and the rule it breaks, every affordance's true value and p(a = 1 | x)
    (eq. 60; red where the likelier value is wrong), the top of p(c | x) with the true category
    marked, and the out-of-distribution flag. Returns ``path``."""
    # the Agg canvas: no display needed, and pyplot's backend is left as it is
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from cap_torch.models.frames import frame_tensors
    from cap_torch.models.scoring import training_rule
    from cap_torch.prediction import predict
    from cap_torch.rules import breaks, variants

    cfg = model.config
    t = frame_tensors(frames, cfg)
    r = frame_tensors(reference, cfg) if reference is not None else t
    rule = training_rule(cfg, r)
    cat, truth, known = t.gt_category.numpy(), t.gt_affordance.numpy(), t.gt_mask.numpy()
    idx = pick_frames(cat, frames.object_id, breaks(rule, cat, truth, known).any(1), n=n, seed=seed)
    cat, truth, known = cat[idx], truth[idx] > 0.5, known[idx]
    variant = variants(rule, cat, truth, known, cfg.categories, cfg.affordances)
    pred = predict(model, frames.images[idx])
    has_cats = pred.out_of_distribution is not None
    width, height = figure_inches(len(idx), len(cfg.affordances), has_cats)
    tile_h = height / max(1, -(-len(idx) // COLUMNS))
    fig = Figure(figsize=(width, height), dpi=DPI, facecolor="white")
    for i, f in enumerate(idx):
        row, col = divmod(i, COLUMNS)
        tile = _Tile(fig, width, height, col * TILE_W + 0.15, height - row * tile_h - PAD_IN)
        name = cfg.categories[cat[i]] if cat[i] >= 0 else "(no category of the model)"
        tile.text(0, f"{name}, object {int(frames.object_id[f])}", bold=True)
        odd = variant[i].split(": ", 1)[1] if ": " in variant[i] else None
        tile.text(1, f"breaks its rule: {odd}" if odd else "follows its category's rule", FLAG if odd else GREY)
        tile.image(frames.images[f])
        _affordance_lines(tile, cfg.affordances, pred.probability[i], truth[i], known[i])
        if has_cats:
            _category_lines(tile, cfg.categories, pred.category_posterior[i], int(cat[i]), len(cfg.affordances),
                            bool(pred.out_of_distribution[i]))
    buf = io.BytesIO()
    FigureCanvasAgg(fig).print_png(buf)
    return write_bytes_atomic(path, buf.getvalue())


class _Tile:
    """One frame's tile of the picture: its top left corner, in inches from the bottom left."""

    def __init__(self, fig, width: float, height: float, x0: float, top: float) -> None:
        self.fig, self.width, self.height, self.x0, self.top = fig, width, height, x0, top

    def text(self, line: int, s: str, color: str = INK, bold: bool = False) -> None:
        y = self.top - LINE_IN * line - (FRAME_IN + PAD_IN if line >= 2 else 0)  # lines 2.. are below the frame
        self.fig.text(self.x0 / self.width, y / self.height, s, family="monospace", fontsize=8.5, color=color,
                      weight="bold" if bold else "normal", va="top")

    def image(self, frame: np.ndarray) -> None:
        w, h = self.width, self.height
        ax = self.fig.add_axes((self.x0 / w, (self.top - 2 * LINE_IN - FRAME_IN - PAD_IN / 2) / h, FRAME_IN / w, FRAME_IN / h))
        ax.imshow(frame, interpolation="nearest")
        ax.set_xticks([])
        ax.set_yticks([])


def _affordance_lines(tile: _Tile, affordances, probability: np.ndarray, truth: np.ndarray, known: np.ndarray) -> None:
    """Lines 2 .. 2 + K: each affordance's true value and p(a = 1 | x) (eq. 60), red where wrong."""
    aw = max(len(a) for a in affordances)
    tile.text(2, f"{'':{aw}}  true  p(a|x)", GREY)
    for j, a in enumerate(affordances):
        p = float(probability[j])
        wrong = bool(known[j] and (p > 0.5) != truth[j])
        value = int(truth[j]) if known[j] else "?"
        tile.text(3 + j, f"{a:{aw}}  {value:>4}  {p:6.2f}" + ("  wrong" if wrong else ""), WRONG if wrong else INK)


def _category_lines(tile: _Tile, categories, post: np.ndarray, cat: int, k: int, ood: bool) -> None:
    """Below the affordances: the top of p(c | x) with the true category named, then the flag."""
    cw = max(len(c) for c in categories)
    entries = list(np.argsort(-post, kind="stable")[:TOP])
    if cat >= 0 and cat not in entries:
        entries[-1] = cat  # the true category is always named
    tile.text(3 + k, "p(c|x)", GREY)
    rank = int((post > post[cat]).sum()) + 1 if cat >= 0 else 0
    for m, c in enumerate(entries):
        true = c == cat
        mark = ("  <- true" + (f", rank {rank}" if rank > TOP else "")) if true else ""
        tile.text(4 + k + m, f"  {categories[c]:{cw}}  {post[c]:.2f}{mark}", bold=bool(true))
    tile.text(4 + k + TOP, f"out of distribution: {'yes' if ood else 'no'}", FLAG if ood else GREY, bold=ood)


def card_text(model, *, name: str, model_dir: Path, cfg, identity: Mapping, n_frames: Mapping, table: str,
              figure: bool = True) -> str:
    """The card (Markdown with YAML front matter) of ``model``, trained by run ``name`` with the
    :class:`~cap_torch.models.config.JobConfig` ``cfg`` on the dataset of ``identity``
    (:func:`train.run_identity`), scored in the Markdown ``table``."""
    from cap_torch.models.learners import MEMBER_SEED_STRIDE

    c = model.config
    members = len(getattr(model, "members", [model]))
    ds, tags = _code(identity["dataset"]), ["cap_torch", "robotics", "affordance-prediction", "lerobot", c.learner]
    repo = identity.get("dataset_repo_id") or f"cap_torch/{Path(str(identity['dataset'])).name}"
    front = ["---", "library_name: cap_torch", "license: mit", "tags:", *[f"- {t}" for t in tags],
             "datasets:", f"- {json.dumps(repo)}", "---", ""]  # a JSON string is a YAML scalar: no text can break out
    cameras = list(identity.get("cameras") or [schema.IMAGE, *([schema.BUMPER] if c.second_view else [])])
    what = [f"# cap_torch {c.learner} model (run {_code(name)})", "",
            f"Predicts, from one {c.image_size}x{c.image_size} RGB frame of the robot's front camera"
            + (" and one of its second camera beside it (frames "
               f"{c.input_size[1]}x{c.input_size[0]})" if c.second_view else "") + ", whether the object in "
            f"view affords {', '.join(_code(a) for a in c.affordances)}: p(a = 1 | x) for each (eq. 60)"
            + (f", by way of its category among {', '.join(c.categories)}." if getattr(model, "has_categories", False) else "."), "",
            *_sensors(c, cameras),
            "## The model", "",
            f"- Learner: {LEARNERS.get(c.learner, c.learner)}"]
    if members > 1:
        seeds = [cfg.fit.seed + MEMBER_SEED_STRIDE * m for m in range(members)]
        what.append(f"- {members} fits pooled (seeds {seeds}; `cap_torch.CAPEnsemble`), their temperatures calibrated on the validation split")
    what += [f"- Encoder: a CNN, channels {list(c.channels)}, blocks_per_stage {c.blocks_per_stage}, embed_dim {c.embed_dim}"
             + (f"; n_components {c.n_components} per category" if getattr(model, "has_categories", False) else ""),
             f"- Training: {cfg.fit.steps} steps of batches of {cfg.fit.batch_size}, learning rate {cfg.fit.lr:g}, seed {cfg.fit.seed} "
             "(the run's `eval.json` holds every setting)",
             f"- Dataset: {_code(repo)} at {ds} (LeRobot, sha256 `{identity['dataset_sha256']}`, {identity['dataset_frames']} frames "
             f"of {identity['dataset_episodes']} episodes)",
             f"- Split by object instance {list(identity['split'])} (seed {identity['split_seed']}), labelled frames only: "
             f"{n_frames['train']} training / {n_frames['val']} validation / {n_frames['test']} test frames", "",
             "## Test error", "",
             f"Every learner of the run on the same test split (held-out objects): per frame (eqs. 60, 62), per object "
             f"(each test episode's frames fused) and the calibration error of p(a | x). This model is the `{c.learner}` row; "
             "the run's `eval.md` adds the errors on objects that break their category's rule.", "", table, ""]
    if figure:
        what += ["## Predictions on test frames", "", f"![Predictions of the model on test frames]({FIGURE})", "",
                 "Test frames spread over the categories, objects that break their category's rule (the majority "
                 "affordances of its training frames) among them: each frame's true affordances (`?`: not known) and "
                 "p(a = 1 | x), in red where the likelier value is wrong"
                 + ("; the largest entries of the category posterior p(c | x), the true category marked; and the "
                    "out-of-distribution flag (frames unlike the training frames)." if getattr(model, "has_categories", False) else "."),
                 "Drawn when train.py wrote this card, from the model it trained.", ""]
    what += _use(model, model_dir)
    return "\n".join(front + what)


def _sensors(c, cameras: list[str]) -> list[str]:
    """What a user's rig must match: each camera the model was trained on, its mounting and size."""
    return ["## Sensors to match", "",
            f"The frames must come from these cameras, {c.image_size}x{c.image_size} RGB each (a larger photo of the "
            "front camera's view is cropped to square and scaled down by `predict`):", "",
            *(f"- `{k}`: {schema.CAMERA_MOUNTS.get(k, 'unknown')}" for k in cameras), ""]


def _use(model, model_dir: Path) -> list[str]:
    """The card's snippets: loading and predicting, and growing a model with categories."""
    c, what = model.config, []
    sh, frame = shlex.quote(str(model_dir)), "front.png,bumper.png" if c.second_view else "frame.png"
    what += ["## Use", "", f"train.py wrote this folder as {_code(model_dir)}.", "", "```python", "import cap_torch", "",
             f"model = cap_torch.load_pretrained({json.dumps(str(model_dir))})",
             "pred = cap_torch.predict(model, images)  # uint8 (B, H, W, 3) frames, image files or a LeRobot dataset folder",
             "pred.probability  # (B, K) p(a = 1 | x)", "```", "", "```bash",
             f"python -m cap_torch.predict {sh} {frame}" + ("   # one frame: both cameras' images, comma-separated" if c.second_view else ""),
             f"python -m cap_torch.predict {sh} DATASET --per-episode --limit 5   # one prediction per object track",
             f"python -m cap_torch.predict {sh} {frame} --suggest   # which affordance to measure next",
             "```", ""]
    if getattr(model, "has_categories", False):
        what += ["## Growing the model", "",
                 "`python -m cap_torch.extend` writes a new model folder with this card and a section on what it learned:", "",
                 "```bash", f"python -m cap_torch.extend {sh} --new-affordance NAME --dataset DIR --out NEW_MODEL",
                 f"python -m cap_torch.extend {sh} --new-category NAME --dataset DIR --out NEW_MODEL", "```", ""]
    return what


def _code(text) -> str:
    """``text`` as inline Markdown code on one line: no backtick, newline or HTML can leave it."""
    flat = " ".join(str(text).split()).replace("`", "'")
    return f"`{flat}`"


def write_card(model_dir: str | Path, *, cfg, identity: Mapping, n_frames: Mapping, table: str, test=None, train=None) -> Path:
    """Write ``README.md`` (:func:`card_text`) and, given ``test`` frames, ``predictions.png``
    (:func:`predictions_figure`, the rules of the ``train`` frames) into the model folder
    ``model_dir``; returns the card's path."""
    from cap_torch.models import load_pretrained

    model_dir = Path(model_dir)
    model = load_pretrained(model_dir).eval()
    figure = test is not None and len(test) > 0
    if figure:
        predictions_figure(model, test, model_dir / FIGURE, reference=train if train is not None and len(train) else None)
    text = card_text(model, name=cfg.name, model_dir=model_dir, cfg=cfg, identity=identity, n_frames=n_frames, table=table, figure=figure)
    return write_text_atomic(model_dir / "README.md", text)
