"""The scripts in apps/: each parses its options, and the estimation study refuses bad
options before any planning or simulation."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

APPS = Path(__file__).resolve().parents[1] / "apps"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"apps_{name}", APPS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("script", sorted(p.name for p in APPS.glob("*.py")))
def test_every_app_answers_help(script):
    done = subprocess.run([sys.executable, str(APPS / script), "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "usage" in done.stdout.lower(), done.stderr


def test_estimation_study_checks_its_options_first(tmp_path, capsys):
    study = _load("estimation_study")
    assert study._seeds("0-2,5,1") == [0, 1, 2, 5]
    for bad in ("x", "3-1", "-2", ","):
        with pytest.raises(ValueError, match="--seeds"):
            study._seeds(bad)
    taken = tmp_path / "e.json"
    taken.write_text("{}")
    for argv, says in ((["--out", str(taken)], "exists"),
                       (["--out", str(tmp_path / "a.json"), "--scenario", "nominal"], "navigation filter"),
                       (["--out", str(tmp_path / "a.json"), "--controller", "pid"], "is not one of"),
                       (["--out", str(tmp_path / "a.json"), "--seeds", "0-x"], "--seeds")):
        assert study.main(argv) == 2
        assert says in capsys.readouterr().err
    assert taken.read_text() == "{}" and not (tmp_path / "a.json").exists()
