"""``afp masker train`` -> ``afp masks predict`` -> a mask store that reads back; ``afp masks show``; errors."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from typer.testing import CliRunner

from afp.cli.masker import app as masker_app
from afp.cli.masks import app as masks_app
from afp.mask_store import MaskStore

runner = CliRunner()


def _train(data: Path, out: Path, *extra: str):
    return runner.invoke(masker_app, [
        "train", "--data", str(data), "--out", str(out), "--preset", "small", "--text-encoder", "hashing",
        "--max-steps", "3", "--batch-size", "2", "--no-progress",
        "--set", "model.num_frames=3", "--set", "data.short_side=32", "--set", "data.val_fraction=0.5", *extra,
    ])


def test_train_predict_show_chain(tmp_path: Path, lerobot_feature_root: Path, lerobot_store_root: Path):
    run = tmp_path / "run"
    res = _train(lerobot_feature_root, run)
    assert res.exit_code == 0, res.output
    ckpt = sorted((run / "checkpoints").iterdir())[-1]
    meta = json.loads((ckpt / "masker.json").read_text())
    assert meta["step"] == 3 and meta["model"]["text_dim"] == 256 and "random init" in meta["weights_source"]
    assert (run / "log.jsonl").is_file() and (run / "curves.png").is_file() and (run / "config.yaml").is_file()

    store = tmp_path / "masks"
    res = runner.invoke(masks_app, ["predict", "--model", str(run), "--dataset", str(lerobot_store_root), "--out", str(store),
                                    "--batch-size", "2", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "frames/s" in res.output
    s = MaskStore(store)
    assert s.episodes() == [0, 1, 2] and s.cameras == {"front": [40, 56]}
    m = s.read_episode(1)["front"]
    assert m.shape == (7, 40, 56) and 0 <= m.min() and m.max() <= 1 and m.std() > 0
    assert s.meta["num_frames"] == 3 and s.meta["text_encoder"] == "hashing"

    # Resumable: a second run skips finished episodes; a lost episode is redone.
    s.episode_path(2).unlink()
    res = runner.invoke(masks_app, ["predict", "--model", str(run), "--dataset", str(lerobot_store_root), "--out", str(store),
                                    "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "skipping 2 episode(s)" in res.output and MaskStore(store).episodes() == [0, 1, 2]

    # The masks are those of the checkpoint, the same as predicting directly.
    from afp.masker.predict import MaskPredictor
    from afp.masker.sources import read_source

    pred = MaskPredictor(ckpt)
    ep = read_source(lerobot_store_root)[1]
    frames = torch.stack([ep.load(i)[0] for i in range(ep.n_frames)])
    direct = pred.predict_frames(frames, ep.instruction)
    torch.testing.assert_close(direct, MaskStore(store).read_episode(1)["front"], atol=1e-3, rtol=0)  # float16 store

    png = tmp_path / "show" / "ep1.png"
    res = runner.invoke(masks_app, ["show", "--store", str(store), "--dataset", str(lerobot_store_root), "--episode", "1",
                                    "--out", str(png), "--frames", "4"])
    assert res.exit_code == 0, res.output
    from PIL import Image

    with Image.open(png) as im:
        assert im.size == (4 * 56 * 4, 40 * 4)  # 40 px frames enlarged x4 to reach the 128 px minimum
    with Image.open(png.with_suffix(".gif")) as im:
        assert im.n_frames == 7


def test_predict_into_dataset_copy(tmp_path: Path, lerobot_store_root: Path, lerobot_video_root: Path, paper_root: Path):
    run = tmp_path / "run"
    assert _train(paper_root, run).exit_code == 0
    # A video dataset (decoded with pyav): masks for every frame at the camera's resolution.
    res = runner.invoke(masks_app, ["predict", "--model", str(run), "--dataset", str(lerobot_video_root), "--out",
                                    str(tmp_path / "vstore"), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert MaskStore(tmp_path / "vstore").read_episode(1)["top"].shape == (5, 32, 48)
    copy = tmp_path / "copy"
    res = runner.invoke(masks_app, ["predict", "--model", str(run), "--dataset", str(lerobot_store_root), "--out",
                                    str(tmp_path / "store"), "--write-dataset", str(copy), "--no-progress"])
    assert res.exit_code == 0, res.output
    from afp.masker.sources import open_lerobot

    ds = open_lerobot(copy)
    item = ds[8]  # episode 1, frame 1
    assert item["observation.afp_mask.front"].shape == (1, 40, 56)
    expected = MaskStore(tmp_path / "store").get(1, 1, "front")
    torch.testing.assert_close(item["observation.afp_mask.front"][0], expected)
    src = open_lerobot(lerobot_store_root)[8]
    torch.testing.assert_close(item["observation.images.front"], src["observation.images.front"])


class _Flat:
    """A CLI result with its output's whitespace collapsed (rich may wrap long messages)."""

    def __init__(self, res) -> None:
        self.exit_code, self.exception = res.exit_code, res.exception
        self.output = " ".join(res.output.split())


def test_user_errors_exit_2_without_traceback(tmp_path: Path, paper_root: Path):
    res = _Flat(runner.invoke(masker_app, ["train", "--out", str(tmp_path / "r")]))
    assert res.exit_code == 2 and "no training data" in res.output
    res = _Flat(_train(paper_root, tmp_path / "r2", "--set", "model.d_model=60"))
    assert res.exit_code == 2 and "model" in res.output and "divisible" in res.output
    res = _Flat(_train(tmp_path / "missing", tmp_path / "r3"))
    assert res.exit_code == 2 and "does not exist" in res.output
    res = _Flat(runner.invoke(masker_app, ["train", "--data", str(paper_root), "--out", str(tmp_path / "r4"), "--resume",
                                           "--set", "preset=small", "--set", "model.text_encoder=hashing"]))
    assert res.exit_code == 2 and "no checkpoints to resume from" in res.output
    res = _Flat(runner.invoke(masks_app, ["predict", "--model", str(tmp_path / "nope"), "--dataset", str(paper_root)]))
    assert res.exit_code == 2 and "not a LeRobot v3 dataset" in res.output
    assert isinstance(res.exception, SystemExit)  # a clean exit, not an escaped exception
