"""Pipeline faults (issue #7): broken dataset files (images, tables) and the --skip-bad-samples flag.

Covered elsewhere, not repeated here: checkpoint writes interrupted at every stage (an exception, Ctrl-C or
SIGKILL during the temp-file write, at the fsync, at os.replace) and checkpoints holding pickled objects
refused by every loader (tests/training/test_checkpoint_safety.py), unreadable / foreign checkpoints and
every other bad file given to a command (tests/test_cli_errors.py), and a NaN loss stopping training with
the last good checkpoint kept (test_nan_stops_training_and_keeps_the_last_good_checkpoint).
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from detr3d.datasets.export import export_nuscenes
from detr3d.datasets.nuscenes import NuScenesDataset, SampleFileError, open_nuscenes

VERSION = "v1.0-mini"
SPLIT = "all"


@pytest.fixture(scope="module")
def clean_root(tmp_path_factory):
    pytest.importorskip("nuscenes")  # only the dataset tests need the devkit and Pillow
    pytest.importorskip("PIL")
    path = tmp_path_factory.mktemp("nuscenes_clean")
    export_nuscenes(path, VERSION, train_scenes=1, val_scenes=1, samples_per_scene=2)
    return path


@pytest.fixture
def root(clean_root, tmp_path):
    """A private copy of the exported root (open_nuscenes caches per path: every test gets a new path)."""
    path = tmp_path / "nuscenes"
    shutil.copytree(clean_root, path)
    return path


def _image(ds: NuScenesDataset, index: int, cam: int = 0) -> Path:
    return Path(ds.geometry(index)["image_files"][cam])


# --------------------------------------------------------------------------------------------- images
def _corrupt(path: Path) -> None:
    path.write_bytes(b"\xff\xd8\xff\xe0 not really a JPEG" + bytes(range(256)) * 4)


def _truncate_half(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize(
    "damage", [_corrupt, _truncate_half, Path.unlink], ids=["corrupt", "truncated", "missing"]
)
def test_broken_image_raises_naming_the_file_and_the_sample(root, damage):
    ds = NuScenesDataset(root, VERSION, SPLIT)
    assert len(ds) == 4
    path = _image(ds, 1, cam=3)
    token = ds.sample_tokens[1]
    damage(path)
    ds[0], ds[2]  # the other samples still load  # noqa: B018
    with pytest.raises(SampleFileError, match=re.escape(str(path))) as info:
        ds[1]
    assert token in str(info.value)


@pytest.mark.parametrize("damage", [_corrupt, _truncate_half], ids=["corrupt", "truncated"])
def test_skip_bad_samples_replaces_an_undecodable_sample_and_counts_it(root, damage):
    ds = NuScenesDataset(root, VERSION, SPLIT, skip_bad_samples=True)
    bad = ds.sample_tokens[1]
    damage(_image(ds, 1))
    with pytest.warns(RuntimeWarning, match=bad):
        sample = ds[1]
    assert sample["meta"]["sample_token"] == ds.sample_tokens[2]  # the next good sample
    assert ds.num_skipped == 1 and str(_image(ds, 1)) in ds.skipped[bad]
    assert ds[1]["meta"]["sample_token"] == ds.sample_tokens[2]  # known bad: skipped without a new warning
    assert ds.num_skipped == 1
    assert [ds[i]["meta"]["sample_token"] for i in (0, 2, 3)] == [ds.sample_tokens[i] for i in (0, 2, 3)]


def test_skip_bad_samples_drops_samples_with_missing_images(root):
    full = NuScenesDataset(root, VERSION, SPLIT)
    tokens = list(full.sample_tokens)
    _image(full, 2, cam=5).unlink()
    with pytest.warns(RuntimeWarning, match="missing image"):
        ds = NuScenesDataset(root, VERSION, SPLIT, skip_bad_samples=True, nusc=full.nusc)
    assert ds.sample_tokens == tokens[:2] + tokens[3:]
    assert ds.num_skipped == 1 and tokens[2] in ds.skipped
    assert [ds[i]["meta"]["frame_index"] for i in range(len(ds))] == [0, 1, 1]  # frames follow the samples


def test_skip_bad_samples_with_no_readable_sample_raises(root):
    ds = NuScenesDataset(root, VERSION, SPLIT, skip_bad_samples=True)
    for i in range(len(ds)):
        _corrupt(_image(ds, i))
    with pytest.warns(RuntimeWarning), pytest.raises(SampleFileError, match="no sample of the 4"):
        ds[0]


# --------------------------------------------------------------------------------------------- tables
def test_truncated_annotation_table_raises_naming_the_table(root):
    table = root / VERSION / "sample_annotation.json"
    data = table.read_bytes()
    table.write_bytes(data[: len(data) // 2])
    with pytest.raises(SampleFileError, match=re.escape(str(table.resolve()))):
        open_nuscenes(root, VERSION)


def test_annotation_table_missing_records_loads_with_fewer_boxes(root):
    """A table cut at a record boundary is valid JSON: the devkit opens it and the samples lose boxes."""
    table = root / VERSION / "sample_annotation.json"
    records = json.loads(table.read_text())
    assert len(records) > 2
    full = NuScenesDataset(root, VERSION, SPLIT)
    before = sum(len(full.annotations(i)["meta"]["annotation_tokens"]) for i in range(len(full)))
    kept = {r["token"] for r in records[: len(records) // 2]}
    cut = []
    for r in records[: len(records) // 2]:  # keep the prev / next chain consistent, as the devkit needs
        cut.append(
            {
                **r,
                "prev": r["prev"] if r["prev"] in kept else "",
                "next": r["next"] if r["next"] in kept else "",
            }
        )
    table.write_text(json.dumps(cut))
    moved = root.parent / "cut"
    shutil.copytree(root, moved)  # a new path: open_nuscenes caches per root
    ds = NuScenesDataset(moved, VERSION, SPLIT)
    after = sum(len(ds.annotations(i)["meta"]["annotation_tokens"]) for i in range(len(ds)))
    assert 0 < after < before


def test_missing_table_folder_names_the_folder(tmp_path):
    pytest.importorskip("nuscenes")  # without the devkit the error names the missing extra instead
    with pytest.raises(FileNotFoundError, match=re.escape(str((tmp_path / VERSION).resolve()))):
        NuScenesDataset(tmp_path, VERSION, SPLIT)


def test_skip_bad_samples_is_a_command_line_flag(root):
    from detr3d.cli import _overrides, _parser
    from detr3d.config import load_config
    from detr3d.datasets.build import build_dataset

    base = ["train", "--data", "nuscenes", "--root", str(root), "--version", VERSION, "--split", SPLIT]
    for flags, expected in (([], False), (["--skip-bad-samples"], True)):
        config = load_config("demo", _overrides(_parser().parse_args([*base, *flags])))
        assert build_dataset(config.data, config.model.normalization).skip_bad_samples is expected
