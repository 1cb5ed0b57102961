"""The model card train.py writes (README.md + predictions.png in the model folder), and
``python -m cap_torch.extend`` appending to it."""

import json
from pathlib import Path

import numpy as np
import pytest
from test_train import ROOT, tiny_dataset  # noqa: F401  (the session's tiny recorded dataset)

from cap_torch import model_card
from cap_torch.errors import run_cli


@pytest.fixture(scope="module")
def smoke_run(tiny_dataset, tmp_path_factory):  # noqa: F811
    """train.py's smoke preset (CA-full alone) on two of the tiny dataset's three affordances
    (the third is left for extend to learn), in this process."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_script", ROOT / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    out = tmp_path_factory.mktemp("card")
    args = ["--config", "smoke", f"--dataset={tiny_dataset}", f"--out_dir={out}", "--learners=ca_full",
            "--model.affordances=traversable,movable", "--fit.num_threads=1", "--jobs=1"]
    assert run_cli(train.main, args) == 0
    return out / "smoke"


def png_size(path: Path) -> tuple[int, int]:
    """Width and height from a PNG's header (its IHDR chunk)."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


@pytest.mark.slow
def test_smoke_train_writes_the_card_and_the_picture(smoke_run):
    from PIL import Image

    model_dir = smoke_run / "model"
    card = (model_dir / "README.md").read_text()
    ev = json.loads((smoke_run / "eval.json").read_text())
    assert card.startswith("---\nlibrary_name: cap_torch\n") and "\ntags:\n- cap_torch\n" in card
    assert f"datasets:\n- \"{ev['identity']['dataset_repo_id']}\"\n---\n" in card  # the dataset's name, not a local path
    assert ev["identity"]["dataset_repo_id"] == "cap_torch/" + Path(ev["identity"]["dataset"]).name
    assert "## Sensors to match" in card and "- `observation.images.front`: on the chassis' front edge" in card
    assert f"sha256 `{ev['identity']['dataset_sha256']}`" in card
    n = ev["n_frames"]
    assert f"{n['train']} training / {n['val']} validation / {n['test']} test frames" in card
    table = (smoke_run / "eval.md").read_text().split("\n\n")[1]  # eval.md: title, the test table, the rule tables
    assert table.startswith("| learner |") and table in card
    assert f'cap_torch.load_pretrained("{model_dir}")' in card and f"python -m cap_torch.predict {model_dir} " in card
    assert "](predictions.png)" in card and "## Growing the model" in card
    # the picture: a PNG of one tile per shown frame (12, or every test frame when fewer)
    shown = min(model_card.N_FRAMES, n["test"])
    w, h = model_card.figure_inches(shown, 2)
    assert png_size(model_dir / model_card.FIGURE) == (round(w * model_card.DPI), round(h * model_card.DPI))
    with Image.open(model_dir / model_card.FIGURE) as img:
        pixels = np.asarray(img.convert("RGB"))
    assert pixels.shape[1] >= 4 * 250 and len(np.unique(pixels.reshape(-1, 3), axis=0)) > 100  # frames, not a blank page
    assert not list(model_dir.glob(".*.tmp"))


@pytest.mark.slow
def test_extend_appends_its_section_and_keeps_the_card(smoke_run, tmp_path, capsys, tiny_dataset):  # noqa: F811
    from cap_torch.extend.__main__ import main as extend

    src = smoke_run / "model"
    out = tmp_path / "grown"
    rc = run_cli(extend, [str(src), "--new-affordance", "supportive", "--dataset", str(tiny_dataset), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    before, after = (src / "README.md").read_text(), (out / "README.md").read_text()
    assert after.startswith(before.rstrip("\n") + "\n\n## Extension 1: new affordance `supportive`")
    assert after.count("\n---\n") == 1 and after.count("## Test error") == 1  # one front matter, the first card once
    assert (out / model_card.FIGURE).read_bytes() == (src / model_card.FIGURE).read_bytes()  # the card's picture came along


def test_a_dp_model_is_drawn_without_categories(tiny_dataset, tmp_path):  # noqa: F811
    from cap_torch.data import load_frames
    from cap_torch.models import CAPModel, ModelConfig

    dp = CAPModel(ModelConfig(learner="dp", affordances=("traversable", "movable"), image_size=16, channels=(4, 8),
                              blocks_per_stage=0, embed_dim=3)).eval()
    path = model_card.predictions_figure(dp, load_frames(tiny_dataset), tmp_path / "dp.png", n=3)
    w, h = model_card.figure_inches(3, 2, has_categories=False)
    assert png_size(path) == (round(w * model_card.DPI), round(h * model_card.DPI))
    assert h < model_card.figure_inches(3, 2)[1]


@pytest.mark.parametrize("n, first_category, counts", [
    (4, [11, 10], {10: 1, 11: 1, 20: 1, 21: 1}),  # one frame of every object
    (5, [11, 11, 10], {10: 1, 11: 2, 20: 1, 21: 1}),  # then a second frame of each category's first object
    (99, [11, 11, 10, 10], {10: 2, 11: 2, 20: 2, 21: 1}),  # every frame
])
def test_pick_frames_spreads_over_categories_and_objects_breakers_first(n, first_category, counts):
    category = np.array([0, 0, 0, 0, 1, 1, 1])
    obj = np.array([10, 11, 10, 11, 20, 21, 20])
    odd = np.array([False, True, False, True, False, False, False])  # object 11 breaks category 0's rule
    idx = model_card.pick_frames(category, obj, odd, n=n, seed=0)
    assert len(set(idx.tolist())) == len(idx) == sum(counts.values())
    assert (np.diff(category[idx]) >= 0).all()  # grouped by category
    assert obj[idx][category[idx] == 0].tolist() == first_category  # the rule breaker first, its frames together
    assert dict(zip(*np.unique(obj[idx], return_counts=True))) == counts


def test_text_that_reaches_the_card_cannot_leave_its_place(smoke_run):
    """A dataset path with a newline and YAML, a run name with backticks and HTML: the front matter
    keeps its keys, the headings and snippets their shape."""
    from cap_torch.config import load_config
    from cap_torch.models import JobConfig, load_pretrained

    model = load_pretrained(smoke_run / "model")
    ev = json.loads((smoke_run / "eval.json").read_text())
    identity = dict(ev["identity"], dataset="/data/x\nlicense: evil\nbase_model: y", dataset_repo_id="cap_torch/x\nlicense: evil")
    cfg = load_config(JobConfig, "train", "smoke", [])
    card = model_card.card_text(model, name="a`b<script>", model_dir=Path("/tmp/my model; rm -rf ~"), cfg=cfg, identity=identity,
                                n_frames=ev["n_frames"], table="", figure=False)
    front = card.split("\n---\n")[0]
    keys = [line.split(":")[0] for line in front.splitlines() if ":" in line and not line.startswith("- ")]
    assert keys == ["library_name", "license", "tags", "datasets"] and '- "cap_torch/x\\nlicense: evil"' in front
    assert "# cap_torch ca_full model (run `a'b<script>`)" in card
    assert "python -m cap_torch.predict '/tmp/my model; rm -rf ~' frame.png" in card
    assert all(line.count("`") % 2 == 0 for line in card.splitlines() if not line.startswith("```"))
