"""derbench as an installed library: the packages the wheel lists, the feeder data shipped as
``derbench.feeders`` (the top-level ``feeders/`` folder), read through importlib.resources."""

import fnmatch
import tomllib
from importlib import resources
from pathlib import Path

import pytest

from derbench.grid import manifest
from derbench.grid.manifest import available_feeders, feeder_name, feeders_dir, load_manifest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]


def test_the_listed_packages_are_every_package_of_the_tree():
    tree = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "derbench").rglob("__init__.py")}
    assert set(SETUPTOOLS["packages"]) == tree | {"derbench.feeders"}
    assert SETUPTOOLS["package-dir"] == {"derbench.feeders": "feeders"}


def test_every_feeder_file_matches_a_package_data_glob():
    globs = SETUPTOOLS["package-data"]["derbench.feeders"]
    files = [p.relative_to(ROOT / "feeders").as_posix() for p in (ROOT / "feeders").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".py"]
    assert len(files) > 40
    # setuptools' recursive glob: '**/' matches zero or more folders
    missed = [f for f in files if not any(fnmatch.fnmatch(f, g) or fnmatch.fnmatch(f, g.removeprefix("**/"))
                                          for g in globs)]
    assert not missed


def test_the_feeders_are_read_from_the_package(monkeypatch):
    monkeypatch.delenv("DERBENCH_FEEDERS", raising=False)
    root = resources.files("derbench.feeders")
    assert isinstance(root, Path) and feeders_dir() == root  # (editable install: the checkout's feeders/)
    assert {"ieee13", "ieee37", "ieee123", "ieee8500"} <= set(available_feeders())
    assert load_manifest("ieee37").master.is_file()


def test_derbench_feeders_overrides_the_package(monkeypatch, tmp_path):
    (tmp_path / "tiny.toml").write_text("")
    monkeypatch.setenv("DERBENCH_FEEDERS", str(tmp_path))
    assert feeders_dir() == tmp_path and available_feeders() == ["tiny"]


def test_a_package_outside_the_filesystem_is_copied_out_once(tmp_path):
    import zipfile

    with zipfile.ZipFile(tmp_path / "f.zip", "w") as z:
        z.writestr("pkg/ieee1.toml", "x = 1")
        z.writestr("pkg/sub/a.dss", "clear")
    out = manifest._extracted(zipfile.Path(tmp_path / "f.zip", "pkg/"))
    assert (out / "ieee1.toml").read_text() == "x = 1" and (out / "sub" / "a.dss").read_text() == "clear"


@pytest.mark.parametrize("given, name", [("IEEE37", "ieee37"), ("Ieee123", "ieee123"), ("ieee13", "ieee13"),
                                         ("nope", "nope"), ("some/where.toml", "some/where.toml")])
def test_feeder_names_are_case_insensitive(given, name):
    assert feeder_name(given) == name


def test_an_upper_case_feeder_is_the_same_compiled_feeder():
    from derbench.grid.feeder import load_feeder

    assert load_feeder("IEEE13") is load_feeder("ieee13")
    with pytest.raises(ValueError, match="unknown feeder 'IEEE999'.*ieee37"):
        load_feeder("IEEE999")
