"""One contract for growing a model folder (``python -m cap_torch.extend``): each kind of growth
on each kind of learner works or refuses in one line, every part of the source reaches the grown
folder or is refused by name, ``--adapt`` checks the recording's condition, the ONNX check's
tolerance follows float32 arithmetic, and the package's modules import downwards only."""

from __future__ import annotations

import ast
import copy
import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from cap_torch import schema
from cap_torch.errors import CapError, run_cli
from cap_torch.models import CAPModel, ModelConfig, load_pretrained, ood

ROOT = Path(__file__).resolve().parent.parent
EXTEND = ROOT / "cap_torch" / "extend"
SIX = ("box", "cabinet", "chair", "door", "shelf", "table")
TINY = dict(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)
WINTER = np.array([0.35, 0.4, 0.6])  # a recording's colours under the dim, blue light


# -- the package's shape ------------------------------------------------------------------------

def _modules() -> dict[str, ast.Module]:
    return {p.name: ast.parse(p.read_text()) for p in sorted(EXTEND.glob("*.py"))}


def test_each_kind_is_a_module_of_one_contract_chosen_from_one_table():
    from cap_torch.extend.growth import GROWTH

    assert set(GROWTH) == {"new_affordance", "new_category", "adapt", "continuous"}
    for kind, module in GROWTH.items():
        for name in ("check", "grow", "card_section", "summary"):
            assert callable(getattr(module, name, None)), f"{module.__name__} has no {name}()"
        assert module.FLAG == "--" + kind.replace("_", "-")


def test_the_package_only_re_exports_and_its_modules_import_downwards():
    from test_house import circles, import_graph

    trees = _modules()
    init = trees.pop("__init__.py")
    assert all(isinstance(n, (ast.Import, ast.ImportFrom, ast.Assign, ast.Expr)) for n in init.body), "code in extend/__init__.py"
    found = []
    for name, tree in trees.items():
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module == "cap_torch.extend":
                found.append(f"{name} imports its own package")
            if isinstance(node, ast.ImportFrom):
                found += [f"{name} imports the private {a.name} from {node.module}" for a in node.names if a.name.startswith("_")]
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                found += [f"{name}:{node.name} imports inside a function" for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert not found, found
    graph = {m: t for m, t in import_graph(ROOT / "cap_torch").items() if m.startswith("cap_torch.extend")}
    inner = {m: {t for t in ts if t in graph} for m, ts in graph.items()}
    assert not circles(inner), circles(inner)


# -- the ONNX check ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sharp_adaptation():
    """A tiny model adapted to a mild change of light whose stage-feature Gaussians are tight (a
    tenth of the fitted spread, as a trained encoder's features are): every frame scores hundreds
    to thousands under the condition gate, so float32 rounds its log p(c | x) by ~1e-4."""
    from cap_torch.extend.adapt import adapt_member
    from cap_torch.models.synthetic import synthetic_frames

    frames = synthetic_frames(2, 8, image_size=16, seed=1, label_fraction=1.0)
    mild = (frames.images.astype(float) * np.array([0.8, 0.85, 0.95])).astype(np.uint8)
    torch.manual_seed(0)
    source = CAPModel(ModelConfig(**TINY)).eval()
    ood.fit_feature_density(source, frames.images, quantile=0.01)
    adapted = adapt_member(source, mild[:60], torch.from_numpy(frames.category[:60]).long())
    adapted.condition_whiten.mul_(10.0)
    return source, adapted, mild[60:92]


def test_the_onnx_check_passes_float32_rounding_and_refuses_a_wrong_graph(sharp_adaptation, tmp_path):
    from cap_torch.extend.folder import check_export
    from cap_torch.models import export_onnx

    source, adapted, images = sharp_adaptation
    export_onnx(adapted, tmp_path / "adapted.onnx", check=False)
    check_export(adapted, tmp_path / "adapted.onnx", images)  # a correct export: float32 rounding alone
    export_onnx(source, tmp_path / "stale.onnx", check=False)
    with pytest.raises(CapError, match="differs from PyTorch"):
        check_export(adapted, tmp_path / "stale.onnx", images)  # the graph before the adaptation
    off = copy.deepcopy(adapted)
    with torch.no_grad():
        off.heads.bias.add_(1e-3)  # one affordance logit a thousandth off: far past float32's rounding
    with pytest.raises(CapError, match="differs from PyTorch"):
        check_export(off, tmp_path / "adapted.onnx", images)
    with torch.no_grad():
        off = copy.deepcopy(adapted)
        off.category_head.mean[:, -1].add_(0.05)  # the new condition's components moved a little
    with pytest.raises(CapError, match="differs from PyTorch"):
        check_export(off, tmp_path / "adapted.onnx", images)


# -- the command on folders that train.py wrote ------------------------------------------------

def _write(root: Path, frames, appearance: str) -> Path:
    """``frames`` as a recording of appearance condition ``appearance`` with both continuous
    affordances measured on every frame (a push needs more force the later the category)."""
    from cap_torch.data import DatasetWriter

    rng = np.random.default_rng(0)
    writer = DatasetWriter(root, fps=4, image_size=frames.images.shape[1], continuous=True)
    for obj in np.unique(frames.object_id):
        rows = np.flatnonzero(frames.object_id == obj)
        c = int(frames.gt_category[rows[0]])
        episode = [{
            schema.IMAGE: frames.images[i], schema.STATE: frames.state[i], schema.ACTION: frames.action[i],
            schema.AFFORDANCE: frames.affordance[i], schema.AFFORDANCE_MASK: frames.affordance_mask[i],
            schema.CATEGORY: frames.category[i], schema.GT_AFFORDANCE: frames.gt_affordance[i],
            schema.GT_CATEGORY: frames.gt_category[i], schema.GT_OBJECT_ID: frames.object_id[i],
            schema.CONTINUOUS_VALUE: np.array([5.0 + 8.0 * c + rng.normal(), 0.1 * c + 0.01 * rng.normal()], np.float32),
            schema.CONTINUOUS_MASK: np.ones(2, bool), schema.CONTINUOUS_CENSORED: np.zeros(2, bool),
        } for i in rows]
        writer.add_episode(episode)
    return writer.finalize(extra_info={"config": {"appearance": appearance}})  # as the recorder writes its SimConfig


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A default-condition recording of six categories, models trained on it by train.py's smoke
    preset (one CA-full, one CA-chain and one DP fit, a pool of two CA-full fits), and a winter
    recording of seven categories that measures every affordance and both continuous ones."""
    from cap_torch.models.synthetic import synthetic_frames

    root = tmp_path_factory.mktemp("growing")
    six = synthetic_frames(4, 4, image_size=16, seed=1, label_fraction=1.0, measured=schema.AFFORDANCES, categories=SIX)
    seven = synthetic_frames(4, 4, image_size=16, seed=2, label_fraction=1.0, measured=schema.AFFORDANCES)
    seven = dataclasses.replace(seven, images=(seven.images.astype(float) * WINTER).astype(np.uint8))
    default, winter = _write(root / "default", six, "default"), _write(root / "winter", seven, "winter")
    spec = importlib.util.spec_from_file_location("train_script", ROOT / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    common = ["--config", "smoke", f"--dataset={default}", f"--model.categories={','.join(SIX)}", "--fit.num_threads=1", "--jobs=1"]
    assert run_cli(train.main, [*common, f"--out_dir={root / 'single'}", "--learners=ca_full,ca_chain,dp"]) == 0
    assert run_cli(train.main, [*common, f"--out_dir={root / 'pool'}", "--learners=ca_full", "--members.ca_full=2"]) == 0
    single = root / "single" / "smoke"
    return {"ca_full": single / "model", "ca_chain": single / "ca_chain" / "model", "dp": single / "dp" / "model",
            "pool": root / "pool" / "smoke" / "model", "default": default, "winter": winter}


def _extend(capsys, *args):
    from cap_torch.extend.__main__ import main

    rc = run_cli(main, [str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _refused(rc, err, out, *words):
    assert rc == 2 and err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    assert not out.exists() and not list(out.parent.glob(f".{out.name}.*"))


KINDS = {"new_affordance": ["--new-affordance", "magnetic"], "new_category": ["--new-category", "ground"],
         "adapt": ["--adapt", "winter"], "continuous": ["--continuous", "push_force"]}
REFUSED = {("new_category", "dp"): "a DP model has no categories to add to",
           ("adapt", "dp"): "a DP model has no category mixtures to adapt"}


def _grew(kind: str, model) -> bool:
    members = getattr(model, "members", [model])
    return {"new_affordance": lambda: model.config.affordances[-1] == "magnetic",
            "new_category": lambda: model.config.categories[-1] == "ground",
            "adapt": lambda: all(m.config.conditions == 2 for m in members),
            "continuous": lambda: model.continuous is not None and model.continuous.names == ("push_force",)}[kind]()


@pytest.mark.slow  # the module's two smoke training runs take 20-40 s on 2 cores
@pytest.mark.parametrize("learner", ["ca_full", "ca_chain", "dp", "pool"])
@pytest.mark.parametrize("kind", list(KINDS))
def test_each_kind_of_growth_on_each_learner_works_or_refuses_in_one_line(world, kind, learner, tmp_path, capsys):
    out = tmp_path / "grown"
    rc, text, err = _extend(capsys, world[learner], *KINDS[kind], "--dataset", world["winter"], "--out", out)
    if (kind, learner) in REFUSED:
        return _refused(rc, err, out, REFUSED[kind, learner])
    assert rc == 0, err
    assert f"model:      {out}" in text
    grown = load_pretrained(out)
    assert _grew(kind, grown)
    src = world[learner]
    for part in ("model.onnx", "predictions.png"):  # train.py draws the card's picture for its first learner alone
        assert (out / part).is_file() == (src / part).is_file(), part
    assert "## Extension 1: " in (out / "README.md").read_text()


@pytest.mark.slow  # the module's two smoke training runs take 20-40 s on 2 cores
def test_every_part_of_the_source_reaches_the_grown_folder_or_is_refused_by_name(world, tmp_path, capsys):
    winter = world["winter"]
    force = tmp_path / "force"
    assert _extend(capsys, world["pool"], "--continuous", "push_force", "--dataset", winter, "--out", force)[0] == 0
    # --adapt keeps the continuous heads: same categories, same embedding
    adapted = tmp_path / "adapted"
    rc, _, err = _extend(capsys, force, "--adapt", "winter", "--dataset", winter, "--out", adapted)
    assert rc == 0, err
    model = load_pretrained(adapted)
    assert model.continuous is not None and model.continuous.names == ("push_force",)
    assert all(m.config.conditions == 2 for m in model.members)
    assert np.isfinite(model.continuous.predict(model, np.zeros((2, 16, 16, 3), np.uint8))).all()
    card = (adapted / "README.md").read_text()
    assert "## Extension 1: continuous affordance `push_force`" in card and "## Extension 2: adaptation" in card
    assert (adapted / "predictions.png").read_bytes() == (world["pool"] / "predictions.png").read_bytes()
    # a new affordance keeps the heads and the conditions, a second quantity keeps all of them
    magnetic = tmp_path / "magnetic"
    rc, _, err = _extend(capsys, adapted, "--new-affordance", "magnetic", "--dataset", winter, "--out", magnetic)
    assert rc == 0, err
    both = tmp_path / "both"
    rc, _, err = _extend(capsys, magnetic, "--continuous", "rest_height", "--dataset", winter, "--out", both)
    assert rc == 0, err
    model = load_pretrained(both)
    assert model.continuous.names == ("push_force", "rest_height") and model.config.affordances[-1] == "magnetic"
    assert all(m.config.conditions == 2 for m in model.members) and (both / "model.onnx").is_file()
    assert "## Extension 4: continuous affordance `rest_height`" in (both / "README.md").read_text()
    # a new category has no regression for its frames: refused, naming the part and what to do
    out = tmp_path / "ground"
    rc, _, err = _extend(capsys, both, "--new-category", "ground", "--dataset", winter, "--out", out)
    _refused(rc, err, out, "continuous affordances", "push_force, rest_height", "--continuous", str(world["pool"]))


@pytest.mark.slow  # the module's two smoke training runs take 20-40 s on 2 cores
def test_adapt_refuses_a_recording_of_another_condition_and_a_condition_adapted_to(world, tmp_path, capsys):
    out = tmp_path / "out"
    rc, _, err = _extend(capsys, world["ca_full"], "--adapt", "winter", "--dataset", world["default"], "--out", out)
    _refused(rc, err, out, f"{world['default']} was recorded under the appearance condition 'default'", "not 'winter'")
    once = tmp_path / "once"
    rc, _, err = _extend(capsys, world["ca_full"], "--adapt", "winter", "--dataset", world["winter"], "--out", once)
    assert rc == 0, err
    rc, _, err = _extend(capsys, once, "--adapt", "winter", "--dataset", world["winter"], "--out", out)
    _refused(rc, err, out, f"{once} is already adapted to 'winter' (extension 1)", str(world["ca_full"]))
