import json

import numpy as np

from pestloc import io
from pestloc.cli import main


def test_version(capsys):
    assert main(["--version"]) == 0
    assert "pestloc 0.1.0" in capsys.readouterr().out


def test_calibrate_real_pairs_writes_json_and_yaml(tmp_path, chessboard_dir, capsys):
    out, yml = tmp_path / "calib.json", tmp_path / "calib.yml"
    rc = main(["calibrate", "--left", str(chessboard_dir / "left*.jpg"), "--right", str(chessboard_dir / "right*.jpg"),
               "--board", "9x6", "--square-mm", "25", "--out", str(out), "--yaml", str(yml)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["format"] == "pestloc.stereo-calibration/1" and d["image_size"] == [640, 480]
    assert 0.40 <= d["rms_px"] <= 0.50 and len(d["rms_per_pair_px"]) == 13
    assert abs(np.linalg.norm(d["T"]) / 25 - 3.34) < 0.01
    err = capsys.readouterr().err
    assert "baseline" in err and "worst pairs" in err
    np.testing.assert_allclose(io.read_calibration(yml).T, d["T"], atol=1e-9)


def test_calibrate_too_few_pairs_one_line(tmp_path, chessboard_dir, capsys):
    rc = main(["calibrate", "--left", str(chessboard_dir / "left0[12].jpg"),
               "--right", str(chessboard_dir / "right0[12].jpg"), "--out", str(tmp_path / "c.json")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error:") and "at least 3" in err[-1]
    assert not (tmp_path / "c.json").exists()


def test_calibrate_no_images(tmp_path, capsys):
    rc = main(["calibrate", "--left", str(tmp_path / "nothing*.png"), "--right", str(tmp_path), "--out",
               str(tmp_path / "c.json")])
    assert rc == 2 and "no images" in capsys.readouterr().err


def test_calibrate_mono_vertical(tmp_path, chessboard_dir):
    out = tmp_path / "mono.json"
    rc = main(["calibrate", "--mono", "--left", str(chessboard_dir / "left*.jpg"), "--baseline-mm", "50",
               "--baseline-axis", "y", "--square-mm", "25", "--out", str(out)])
    assert rc == 0
    c = io.read_calibration(out)
    np.testing.assert_allclose(c.T, [0, -50, 0])
    np.testing.assert_allclose(c.R, np.eye(3))
