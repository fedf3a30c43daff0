"""The protocol's tasks and split files: hashes, the held-out property, bad input."""

import shutil

import pytest

from derbench.errors import DerbenchError
from derbench.protocol import splits as splits_mod
from derbench.protocol import tasks as tasks_mod
from derbench.protocol.splits import generate_split, load_split, recorded_digests, task_sampler
from derbench.protocol.tasks import SIZES, SPLITS, TASKS, get_task

VARIANTS = {"attack-free", "onset", "rearm", "shape", "off-grid"}


@pytest.fixture(scope="module")
def samplers():
    """One training sampler per feeder (they differ in taps and phases, not in windows)."""
    out = {}
    for t in TASKS.values():
        if t.feeder not in out:
            out[t.feeder] = task_sampler(t)
    return out


def test_every_split_file_verifies_and_is_listed():
    sums = recorded_digests()
    for task in TASKS.values():
        for split in SPLITS:
            s = load_split(task, split)
            assert sums[s.file] == s.sha256
    assert len(sums) == len(TASKS) * len(SPLITS)


def test_a_tampered_split_is_refused_naming_the_file_and_both_hashes(tmp_path, monkeypatch):
    shutil.copytree(tasks_mod.SPLITS_DIR, tmp_path / "splits")
    monkeypatch.setattr(tasks_mod, "SPLITS_DIR", tmp_path / "splits")
    monkeypatch.setattr(splits_mod, "SUMS_FILE", tmp_path / "splits" / "SHA256SUMS")
    path = tmp_path / "splits" / "ieee37-imbalance-v1" / "test.json"
    recorded = recorded_digests()["ieee37-imbalance-v1/test.json"]
    load_split("ieee37-imbalance-v1", "test")  # the copy verifies
    path.write_text(path.read_text().replace('"share": 0.3', '"share": 0.31', 1))
    with pytest.raises(DerbenchError) as err:
        load_split("ieee37-imbalance-v1", "test")
    line = str(err.value)
    assert "\n" not in line and str(path) in line and recorded in line
    import hashlib

    assert hashlib.sha256(path.read_bytes()).hexdigest() in line


@pytest.mark.parametrize("task_id", list(TASKS))
def test_test_split_is_held_out_and_covers_the_variants(task_id, samplers):
    task = get_task(task_id)
    sampler = samplers[task.feeder]
    train = {int(s) for s in sampler.train_starts}
    test, val = load_split(task, "test"), load_split(task, "validation")
    if task.size == "full":
        assert len(test.entries) >= 64 and len(val.entries) == 16
    else:  # IEEE 8500
        assert (len(test.entries), len(val.entries)) == (SIZES["reduced"]["test"], SIZES["reduced"]["validation"])
        assert task.feeder == "ieee8500"
    for split in (test, val):
        starts = {e.scenario.profile_start for e in split.entries}
        assert not starts & train, f"{split.file}: training windows {starts & train}"
    assert not {e.scenario.profile_start for e in test.entries} & {e.scenario.profile_start for e in val.entries}
    assert {e.id for e in test.entries}.isdisjoint({e.id for e in val.entries})
    groups = {e.group for e in test.entries}
    assert VARIANTS <= groups
    free = [e for e in test.entries if e.group == "attack-free"]
    assert free and all(e.scenario.attack == "none" for e in free)
    attacked = [e for e in test.entries if e.scenario.attack != "none"]
    assert all(e.scenario.attack == task.task for e in attacked)
    assert {e.scenario.share for e in attacked} - set(sampler.config.train_shares)  # off-grid shares
    assert len({e.scenario.share for e in attacked}) >= 6
    assert {tuple(sorted(e.env)) for e in test.entries if e.group != "core"} >= {
        ("attack_start_s",), ("rearm",), ("osc_offsets",) if task.task == "oscillation" else ("imb_shift",)}
    if sampler.regulator_phases:
        assert {e.scenario.regulator_phase for e in test.entries} == {0, 1, 2}
    # the onsets, shapes and re-arming are not the training env's
    cfg = sampler.config
    for e in test.entries:
        for key, value in e.env.items():
            default = getattr(cfg, key)
            assert (list(default) if isinstance(default, tuple) else default) != value


@pytest.mark.parametrize("task_id", ["ieee37-imbalance-v1", "ieee13-oscillation-v1", "ieee8500-oscillation-v1"])
def test_the_generator_reproduces_the_files(task_id):
    for split in SPLITS:
        assert tuple(generate_split(task_id, split)) == load_split(task_id, split).entries


def test_unknown_task_and_split_are_one_line():
    with pytest.raises(DerbenchError) as err:
        get_task("ieee37-imbalanse-v1")
    line = str(err.value)
    assert "\n" not in line and "did you mean 'ieee37-imbalance-v1'" in line
    assert all(t in line for t in TASKS)
    with pytest.raises(DerbenchError, match=r"unknown split 'train'; known splits: validation, test$"):
        load_split("ieee37-imbalance-v1", "train")


def test_split_files_are_package_data():
    from importlib.resources import files

    root = files("derbench.protocol") / "splits"
    assert (root / "SHA256SUMS").is_file()
    for task in TASKS.values():
        for rel in task.split_files.values():
            assert (root / rel).is_file()
