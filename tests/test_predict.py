"""python -m cap_torch.predict: image files and dataset folders in, eqs. 60-62 out."""

import json

import cv2
import numpy as np
import pytest
import torch

from cap_torch import inference
from cap_torch.errors import CapError, run_cli
from cap_torch.inputs import read_image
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


def test_a_larger_photo_is_the_cameras_view_cropped_to_its_centre_square_and_scaled_down(saved, tmp_path):
    model_dir, _, _, _ = saved
    model = CAPModel.from_pretrained(model_dir)
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 256, (48, 80, 3), dtype=np.uint8)  # a wide photo, three times the camera's height
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))
    by_hand = cv2.resize(photo[:, 16:64], (16, 16), interpolation=cv2.INTER_AREA)  # the centre 48x48, scaled by 1/3
    np.testing.assert_array_equal(read_image(path, 16), by_hand)
    np.testing.assert_allclose(predict(model, [str(path)]).probability, predict(model, by_hand).probability, atol=1e-6)


def test_a_two_camera_model_takes_both_cameras_files_or_one_file_of_both(tmp_path):
    rng = np.random.default_rng(1)
    front, second = (rng.integers(0, 256, (16, 16, 3), dtype=np.uint8) for _ in range(2))
    paths = []
    for name, img in (("front", front), ("second", second), ("both", np.concatenate([front, second], 1))):
        paths.append(tmp_path / f"{name}.png")
        cv2.imwrite(str(paths[-1]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    both = np.concatenate([front, second], axis=1)
    np.testing.assert_array_equal(read_image(f"{paths[0]},{paths[1]}", (16, 32)), both)
    np.testing.assert_array_equal(read_image(paths[2], (16, 32)), both)
    with pytest.raises(CapError, match="pass both as FRONT.png,SECOND.png"):
        read_image(paths[0], (16, 32))
    with pytest.raises(CapError, match="names 2 files but the model takes one image file"):
        read_image(f"{paths[0]},{paths[1]}", 16)


def test_bad_inputs_give_one_line_errors(saved, capsys, tmp_path):
    model_dir, paths, _, big = saved
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((12, 12, 3), np.uint8))
    rc, _, err = _cli(capsys, str(model_dir), str(small))
    assert rc == 2 and "12x12 but the model takes 16x16" in err and "--resize" in err
    rc, out, err = _cli(capsys, str(model_dir), str(small), "--resize", "--json")
    assert rc == 0 and len(json.loads(out)) == 1
    rc, out, err = _cli(capsys, str(model_dir), big, "--json")  # larger than the camera's: taken as it is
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


def test_no_frames_from_python_is_one_error(saved):
    model = CAPModel.from_pretrained(saved[0])
    with pytest.raises(CapError, match="no input frames: the array holds none"):
        predict(model, np.zeros((0, 16, 16, 3), np.uint8))
