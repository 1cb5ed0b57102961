"""python -m cap_torch.predict: image files and dataset folders in, eqs. 60-62 out."""

import json

import cv2
import numpy as np
import pytest
import torch

from cap_torch import inference
from cap_torch.errors import run_cli
from cap_torch.models import CAPModel, ModelConfig
from cap_torch.models.synthetic import synthetic_frames
from cap_torch.prediction import main, predict


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict")
    torch.manual_seed(0)
    model = CAPModel(ModelConfig(image_size=16, channels=(4, 8), blocks_per_stage=0, embed_dim=3)).eval()
    with torch.no_grad():
        model.heads.weight.normal_(0, 1)
        model.heads.bias.normal_(0, 1)
    model.save_pretrained(root / "model")
    frames = synthetic_frames(1, 1, image_size=16, seed=3)
    paths = []
    for i, img in enumerate(frames.images[:3]):
        p = root / f"f{i}.png"
        cv2.imwrite(str(p), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    big = root / "big.png"
    cv2.imwrite(str(big), np.zeros((40, 40, 3), np.uint8))
    return root / "model", paths, frames.images[:3], str(big)


def _cli(capsys, *args):
    rc = run_cli(main, list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_prints_marginals_joint_and_posterior(saved, capsys):
    model_dir, paths, images, _ = saved
    rc, out, err = _cli(capsys, str(model_dir), *paths, "--json")
    assert rc == 0, err
    recs = json.loads(out)
    model = CAPModel.from_pretrained(model_dir)
    log_post, logits = model.factors(images)
    p = inference.marginal(log_post, logits).numpy()
    joint, _ = inference.joint_map(log_post, logits)
    for i, rec in enumerate(recs):
        assert rec["input"] == paths[i]
        np.testing.assert_allclose(list(rec["affordance_probability"].values()), p[i], atol=1e-6)
        assert [int(v) for v in rec["joint"].values()] == joint[i].int().tolist()
        np.testing.assert_allclose(list(rec["category_posterior"].values()), log_post[i].exp().numpy(), atol=1e-6)
        assert sum(rec["category_posterior"].values()) == pytest.approx(1.0, abs=1e-5)
    rc, table, _ = _cli(capsys, str(model_dir), paths[0])
    assert rc == 0 and "p(affordance): traversable=" in table and "joint set:" in table and "category:" in table


def test_measured_affordances_use_eq61(saved, capsys):
    model_dir, paths, images, _ = saved
    rc, out, err = _cli(capsys, str(model_dir), paths[0], "--measured", "movable=1", "--json")
    assert rc == 0, err
    model = CAPModel.from_pretrained(model_dir)
    log_post, logits = model.factors(images[:1])
    expected = inference.conditional(log_post, logits, torch.tensor([[0.0, 1.0, 0.0]]), torch.tensor([[False, True, False]]))
    np.testing.assert_allclose(list(json.loads(out)[0]["affordance_probability"].values()), expected[0].numpy(), atol=1e-6)
    rc, _, err = _cli(capsys, str(model_dir), paths[0], "--measured", "sittable=1")
    assert rc == 2 and "not affordances of this model" in err


def test_bad_inputs_give_one_line_errors(saved, capsys, tmp_path):
    model_dir, paths, _, big = saved
    rc, _, err = _cli(capsys, str(model_dir), big)
    assert rc == 2 and "40x40 but the model takes 16x16" in err and "--resize" in err
    rc, out, err = _cli(capsys, str(model_dir), big, "--resize", "--json")
    assert rc == 0 and len(json.loads(out)) == 1
    rc, _, err = _cli(capsys, str(model_dir), str(tmp_path / "none.png"))
    assert rc == 2 and "cannot read an image" in err
    rc, _, err = _cli(capsys, str(tmp_path), paths[0])
    assert rc == 2 and "not a cap_torch checkpoint" in err


def test_predict_accepts_arrays_and_frames(saved):
    model_dir, _, images, _ = saved
    model = CAPModel.from_pretrained(model_dir)
    a = predict(model, images)
    b = predict(model, synthetic_frames(1, 1, image_size=16, seed=3).subset(np.arange(3)))
    np.testing.assert_array_equal(a.probability, b.probability)
    assert a.out_of_distribution.shape == (3,)
