import subprocess
import sys

import pytest
import yaml

from archive_factory import make_archive
from slscan.cli import main
from slscan.config import discover_archives, load_config
from slscan.errors import SlscanError
from slscan.rig import parse_rig


@pytest.mark.parametrize("cmd", ["patterns", "simulate", "validate", "run", "report", "import-opencv"])
def test_every_command_has_help(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage: slscan" in out and "(default:" in out


def test_patterns_writes_frames_and_rig_block(tmp_path, capsys):
    assert main(["patterns", "--out", str(tmp_path / "p"), "--width", "64", "--height", "32",
                 "--bits-x", "4", "--bits-y", "3"]) == 0
    rig = parse_rig((tmp_path / "p" / "rig.yaml").read_text())
    assert rig["patterns"]["bits_x"] == 4 and len(rig["patterns"]["sequence"]) == 2 + 2 * 4 + 2 * 3
    assert len(list((tmp_path / "p").glob("*.png"))) == len(rig["patterns"]["sequence"])


def test_validate_lists_every_problem_one_line_each(tmp_path, capsys):
    a = make_archive(tmp_path / "scan")
    (a / "poses/pose00/left/003.png").unlink()
    (a / "poses/pose00/right/004.png").write_bytes(b"")
    assert main(["validate", str(a)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("2 problem(s)")
    assert any("frame 003 missing" in ln for ln in out) and any("004.png: empty file" in ln for ln in out)


def test_validate_accepts_good_archive(tmp_path, capsys):
    a = make_archive(tmp_path / "scan")
    assert main(["validate", str(a)]) == 0
    assert capsys.readouterr().out.strip().endswith("valid")


def test_user_error_is_one_line_without_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "slscan.cli", "run", str(tmp_path / "nope")],
                       capture_output=True, text=True)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "no such archive" in r.stderr


def test_simulate_with_a_scene_that_cannot_be_rendered_is_one_line(tmp_path):
    scene = tmp_path / "big_board.yaml"
    scene.write_text("width: 160\nheight: 120\nposes: 1\nboard_views: 1\n"
                     "board: {inner_corners: [9, 6], square_mm: 60.0}\n")
    r = subprocess.run([sys.executable, "-m", "slscan.cli", "simulate", "--scene", str(scene),
                        "--out", str(tmp_path / "a")], capture_output=True, text=True)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "too big for the field" in r.stderr
    assert not (tmp_path / "a").exists()


def test_config_defaults_and_errors(tmp_path):
    cfg = load_config()
    assert cfg["mode"] == "precise" and cfg["fill"]["lanczos_a"] == 2
    bad = tmp_path / "c.yaml"
    bad.write_text(yaml.safe_dump({"fill": {"max_hole_px": -3}}))
    with pytest.raises(SlscanError, match="fill.max_hole_px"):
        load_config(bad)
    bad.write_text(yaml.safe_dump({"mode": "fast"}))
    with pytest.raises(SlscanError, match="mode"):
        load_config(bad)


def test_discover_archives(tmp_path):
    make_archive(tmp_path / "a")
    (tmp_path / "scenes").mkdir()
    (tmp_path / "b.zip").write_bytes(b"")
    assert [p.split("/")[-1] for p in discover_archives(tmp_path)] == ["a", "b.zip"]
