"""Your own data in and out: the folder dataset (PFM, KITTI PNG and NPY disparities, GT at a
higher resolution), training and evaluation on it from the CLI, and predict on many pairs."""

import shutil

import cv2
import numpy as np
import pytest

from smdnets.cli import main
from smdnets.data import create_dataset
from smdnets.data.io import read_disparity, write_kitti_png, write_pfm
from smdnets.engine.predict import find_pairs


@pytest.fixture(scope="module")
def own(tmp_path_factory):
    """A folder dataset made from the tiny synthetic benchmark: 8 train + 4 test pairs, the
    disparities (4x the images, in GT px) as PFM, KITTI PNG and NPY in turn."""
    from smdnets.engine import experiments
    from smdnets.engine.training_data import data_root

    config = experiments.resolve("unet-bimodal-random", "tiny")
    src = data_root(config)
    create_dataset("synthetic", src, "train", profile="tiny")  # generated if missing
    root = tmp_path_factory.mktemp("own")
    for sub in ("left", "right", "disparity", "splits"):
        (root / sub).mkdir()
    writers = [lambda p, d: write_pfm(p.with_suffix(".pfm"), d),
               lambda p, d: write_kitti_png(p.with_suffix(".png"), d),
               lambda p, d: np.save(p.with_suffix(".npy"), d)]  # fmt: skip
    splits = {}
    for split in ("train", "test"):
        for i, line in enumerate((src / "splits" / f"{split}.txt").read_text().split()):
            scene, frame = line.split("/")
            name = f"{split}{frame}"
            shutil.copy(src / scene / "Image0" / f"{frame}.png", root / "left" / f"{name}.png")
            shutil.copy(src / scene / "Image1" / f"{frame}.png", root / "right" / f"{name}.png")
            disp = np.load(src / scene / "Disp0" / f"{frame}.npy")
            writers[i % 3](root / "disparity" / name, disp)
            splits.setdefault(split, []).append(name)
    for split, names in splits.items():
        (root / "splits" / f"{split}.txt").write_text("\n".join(names) + "\n")
    return root


def test_the_folder_dataset_reads_every_disparity_format_in_input_px(own):
    data = create_dataset("folder", own, "test")
    assert len(data) == 4 and len(create_dataset("folder", own, "all")) == 12
    sample = data[0]
    assert tuple(sample.left.shape) == (3, 32, 64) and tuple(sample.disp.shape) == (128, 256)
    assert sample.scale == 4.0  # GT 4x the input: disparities divided by 4
    for i, path in enumerate(sorted((own / "disparity").glob("test*"))):
        stored, valid = read_disparity(path)
        got = data[i]
        np.testing.assert_allclose(got.disp.numpy()[valid], stored[valid] / 4, atol=1 / 256)


def test_bad_folders_are_named(own, tmp_path):
    with pytest.raises(FileNotFoundError, match="left/"):
        create_dataset("folder", tmp_path, "all")
    broken = tmp_path / "broken"
    shutil.copytree(own, broken)
    next((broken / "right").glob("test*.png")).unlink()
    with pytest.raises(FileNotFoundError, match=r"1 pair\(s\) lack a file in left/, right/"):
        create_dataset("folder", broken, "test")
    with pytest.raises(FileNotFoundError, match="no split file"):
        create_dataset("folder", own, "val")


def test_train_and_evaluate_on_a_folder_from_the_cli(own, tmp_path, capsys):
    runs = tmp_path / "runs"
    args = ["train", "--preset", "unet-bimodal-random", "--profile", "tiny", "--set",
            "data.dataset=folder", "--set", f"data.root={own}", "--set", "data.flip=false",
            "--set", "optim.steps=4", "--runs-dir", str(runs), "--quiet"]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "test/none/gt/first4" in out and "EPE_avg" in out


def test_predict_many_pairs_from_folders_and_globs(own, tmp_path, capsys):
    pairs = find_pairs(own / "left", own / "right")
    assert len(pairs) == 12 and pairs[0][0] == "test00000"
    globbed = find_pairs(str(own / "left" / "test*.png"), str(own / "right" / "test*.png"))
    assert [p[0] for p in globbed] == ["test00000", "test00001", "test00002", "test00003"]
    out = tmp_path / "preds"
    args = ["predict", str(own / "left" / "test*.png"), str(own / "right" / "test*.png"),
            "--scale", "2", "--format", "kitti", "--out", str(out), "--quiet"]  # fmt: skip
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == [p[0] for p in globbed]
    disp = np.load(out / "test00001" / "disparity.npy")
    assert disp.shape == (64, 128)
    kitti = cv2.imread(str(out / "test00001" / "disparity_kitti.png"), cv2.IMREAD_UNCHANGED)
    assert kitti.dtype == np.uint16 and kitti.shape == disp.shape
    lonely = tmp_path / "lonely"
    lonely.mkdir()
    shutil.copy(own / "left" / "test00000.png", lonely / "x.png")
    with pytest.raises(ValueError, match="no partner of the same name"):
        find_pairs(lonely, own / "right")


@pytest.mark.slow
@pytest.mark.realdata
def test_training_on_sparse_lidar_gt_redraws_crops_without_gt(realdata, tmp_path, capsys):
    """KITTI's LiDAR GT leaves the upper third of the image empty: the tiny profile's small
    crops of the shipped KITTI pairs often hold no GT pixel and must be drawn again (once this
    stopped training at the first such crop: "has no valid GT pixel to sample points from")."""
    kitti = realdata / "kitti2015" / "training"
    root = tmp_path / "own"
    for sub, src in (("left", "image_2"), ("right", "image_3"), ("disparity", "disp_occ_0")):
        shutil.copytree(kitti / src, root / sub)
    data = create_dataset("folder", root, "all")
    assert len(data) == 2 and not bool(data[0].valid[:100].any())  # no GT in the top rows
    args = ["train", "--preset", "unet-bimodal-random", "--profile", "tiny", "--set",
            "data.dataset=folder", "--set", f"data.root={root}", "--set", "data.flip=false",
            "--set", "data.test_split=all", "--set", "data.train_split=all", "--set",
            "optim.steps=6", "--runs-dir", str(tmp_path / "runs"), "--quiet"]  # fmt: skip
    assert main(args) == 0
    assert "EPE_avg" in capsys.readouterr().out
