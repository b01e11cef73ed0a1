"""`detr3d.config`: round trip, overrides, errors naming the key, the shipped files, ``train --config``."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, fields

import pytest
import torch
from demo_config import demo_model  # tests/ is on sys.path

from detr3d.cli import main
from detr3d.config import (
    CONFIG_NAME,
    Config,
    DataConfig,
    ModelConfig,
    RunConfig,
    TrainConfig,
    apply_overrides,
    config_from_dict,
    config_path,
    load_config,
    parse_override,
    save_config,
    shipped_configs,
)
from detr3d.datasets.rig import padded_size, scaled_image_size

TINY_SET = [
    "--set",
    "model.num_queries=20",
    "--set",
    "model.num_layers=2",
    "--set",
    "model.embed_dims=32",
    "--set",
    "data.image_scale=0.04",
]


@pytest.fixture(autouse=True)
def _restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_round_trip_through_dict_and_file(tmp_path):
    conf = Config(model=demo_model(num_queries=7), train=TrainConfig(lr=1e-3, total_steps=5))
    assert config_from_dict(conf.to_dict()) == conf
    assert config_from_dict(json.loads(json.dumps(conf.to_dict()))) == conf
    path = save_config(conf, tmp_path / "c.json")
    assert load_config(path) == conf
    assert config_from_dict({}) == Config()  # omitted keys keep the defaults
    partial = config_from_dict({"model": {"depth": 18}})
    assert partial.model == ModelConfig(depth=18) and partial.train == TrainConfig()


def test_overrides_parse_json_literals_else_strings(tmp_path):
    assert parse_override("model.num_queries=300") == ("model.num_queries", 300)
    assert parse_override("data.root=/data/nuscenes") == ("data.root", "/data/nuscenes")
    assert parse_override("data.root=null") == ("data.root", None)
    assert parse_override('run.out="a=b"') == ("run.out", "a=b")
    path = save_config(Config(), tmp_path / "c.json")
    conf = load_config(
        path,
        [
            "model.num_queries=300",
            "train.lr=1e-3",
            "train.lr=5e-4",  # the last one wins
            "model.norm_eval=false",
            "data.image_scale=1",  # an int where a float is expected is widened
            "data.root=/data/nuscenes",
            "run.epochs=24",
            "description=hello world",
        ],
    )
    assert conf.model.num_queries == 300 and conf.model.norm_eval is False
    assert conf.train.lr == 5e-4
    assert conf.data.image_scale == 1.0 and isinstance(conf.data.image_scale, float)
    assert conf.data.root == "/data/nuscenes" and conf.run.epochs == 24.0
    assert conf.description == "hello world"
    assert load_config(path, ["data.root=null"]).data.root is None
    base = {"model": {"depth": 50}}
    assert apply_overrides(base, ["model.depth=18"]) == {"model": {"depth": 18}}
    assert base == {"model": {"depth": 50}}  # not modified in place


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["model.nope=1"], "model.nope: unknown key"),
        (["train.learning_rate=1e-3"], "train.learning_rate: unknown key"),
        (["bogus.x=1"], "unknown section 'bogus'"),
        (["colour=red"], "colour: unknown key"),
        (["model.depth.x=1"], "model.depth.x: unknown key"),
        (["model=1"], "model: a section"),
        (["novalue"], "SECTION.KEY=VALUE"),
    ],
)
def test_unknown_keys_are_rejected(tmp_path, overrides, message):
    path = save_config(Config(), tmp_path / "c.json")
    with pytest.raises(ValueError, match=message):
        load_config(path, overrides)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("model.num_queries=abc", r"model\.num_queries: expected int, got 'abc'"),
        ("model.num_queries=3.5", r"model\.num_queries: expected int"),
        ("model.num_queries=true", r"model\.num_queries: expected int"),
        ("model.norm_eval=1", r"model\.norm_eval: expected bool"),
        ("train.lr=fast", r"train\.lr: expected float"),
        ("data.image_scale=big", r"data\.image_scale: expected float or null"),
        ("data.root=3", r"data\.root: expected str or null"),
        ("model.style=[1]", r"model\.style: expected str"),
        ("train.lr=-1", r"train\.lr: expected a positive number"),  # the dataclass's own range check
        ("data.dataset=kitti", r"data\.dataset: expected one of"),
    ],
)
def test_wrong_types_name_the_key_and_the_type(tmp_path, override, message):
    path = save_config(Config(), tmp_path / "c.json")
    with pytest.raises(ValueError, match=message):
        load_config(path, [override])


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="shipped configs"):
        load_config(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_config(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[1]")
    with pytest.raises(ValueError, match="JSON object"):
        load_config(tmp_path / "list.json")
    with pytest.raises(ValueError, match="model: expected an object"):
        config_from_dict({"model": 3})


def test_the_shipped_files_load():
    published = {"detr3d_r101_dcn", "detr3d_r101_dcn_cbgs", "detr3d_vovnet99_trainval"}
    assert {"demo", "detr3d_r50_nuscenes", *published} <= set(shipped_configs())
    for name in published:  # each names its checkpoint and the paper's number
        assert ".pth" in load_config(name).description and "NDS 0.4" in load_config(name).description
    cbgs, vov = load_config("detr3d_r101_dcn_cbgs"), load_config("detr3d_vovnet99_trainval")
    assert cbgs.data.cbgs and cbgs.model == load_config("detr3d_r101_dcn").model
    assert (vov.model.backbone, vov.model.normalization, vov.data.split, vov.data.cbgs) == (
        "vovnet",
        "dd3d",
        "all",
        True,
    )
    for name in shipped_configs():
        assert isinstance(load_config(name), Config)
    r101 = load_config("detr3d_r101_dcn.json")
    m, d, t = r101.model, r101.data, r101.train
    assert (m.depth, m.style, m.num_queries, m.num_layers, m.embed_dims) == (101, "caffe", 900, 6, 256)
    assert (d.dataset, d.image_scale, m.normalization, m.stage_with_dcn) == (
        "nuscenes",
        1.0,
        "caffe",
        (False, False, True, True),
    )
    assert padded_size(scaled_image_size(d.image_scale)) == (928, 1600)
    assert (t.lr, t.weight_decay, t.backbone_lr_mult, t.grad_clip) == (2e-4, 0.01, 0.1, 35.0)
    assert r101.run.epochs == 24 and t.total_steps == 24 * 28130 // t.batch_size
    r50 = load_config("detr3d_r50_nuscenes")
    assert (r50.model.depth, r50.model.style, r50.model.normalization) == (50, "pytorch", "pytorch")
    assert r50.train == r101.train and r50.run.epochs == 24


def test_demo_json_spells_out_every_setting():
    """The demo is defined by its file alone: no setting is left to a dataclass default."""
    values = json.loads(config_path("demo").read_text(encoding="utf-8"))
    for section, cls in (
        ("model", ModelConfig),
        ("data", DataConfig),
        ("train", TrainConfig),
        ("run", RunConfig),
    ):
        assert set(values[section]) == {f.name for f in fields(cls)}, section
    demo = load_config("demo")
    assert demo.run.fit_schedule_to_budget and demo.run.time_budget_s == 1200.0


class _Stop(Exception):
    """Raised by the fake training run: main() lets it through."""


def test_demo_and_plain_train_run_the_demo_config(monkeypatch):
    import detr3d.cli as cli

    seen = []

    def fake_run(config, resume=False, quiet=False):
        seen.append(config)
        raise _Stop

    monkeypatch.setattr(cli, "run_training", fake_run)
    for argv in (["demo", "--minutes", "3", "--val-samples", "5"], ["train"], ["train", "--steps", "7"]):
        with pytest.raises(_Stop):
            main([*argv, "--threads", "1"])
    demo, train, fixed = seen
    assert demo == load_config("demo", ["run.time_budget_s=180.0", "data.val_samples=5", "run.threads=1"])
    assert train == load_config("demo", ["run.threads=1"])
    # A fixed length turns off the schedule fitted to the budget.
    assert fixed.train.total_steps == 7 and not fixed.run.fit_schedule_to_budget and fixed.run.epochs is None


@pytest.mark.slow
def test_train_with_config_writes_the_resolved_config(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--config", "demo", *TINY_SET, "--set", "model.depth=34", "--set", "run.epochs=1"]
    args += ["--set", "run.fit_schedule_to_budget=false"]
    args += ["--set", "data.num_samples=3", "--depth", "18", "--out", str(out), "--quiet", "--threads", "1"]
    assert main(args) == 0
    assert "config.json" in capsys.readouterr().out
    conf = load_config(out / CONFIG_NAME)
    assert conf.model.depth == 18  # the explicit flag beats --set
    assert conf.model.num_queries == 20 and conf.data.image_scale == 0.04
    assert conf.train.batch_size == 2
    assert conf.train.total_steps == 2  # one epoch: ceil(3 samples / the demo's batch 2)
    assert conf.run.out == str(out)
    ckpt = torch.load(out / "last.pth", weights_only=True)
    assert ckpt["step"] == 2 and ckpt["model_config"] == asdict(conf.model)
    assert ckpt["train_config"] == asdict(conf.train)
    # the written file reproduces the run's configuration
    again = tmp_path / "again"
    assert (
        main(["train", "--config", str(out / CONFIG_NAME), "--out", str(again), "--steps", "1", "--quiet"])
        == 0
    )
    conf2 = load_config(again / CONFIG_NAME)
    assert conf2.model == conf.model and conf2.data == conf.data and conf2.train.total_steps == 1


@pytest.mark.slow
def test_flag_only_train_writes_config_json_and_errors(tmp_path, capsys):
    out = tmp_path / "run"
    tiny = ["--image-scale", "0.04", "--layers", "2", "--queries", "20", "--embed-dims", "32"]
    assert main(["train", "--out", str(out), "--num-samples", "1", "--steps", "1", "--quiet", *tiny]) == 0
    conf = load_config(out / CONFIG_NAME)
    assert conf.model.num_queries == 20 and conf.train.total_steps == 1 and conf.data.num_samples == 1
    assert main(["train", "--out", str(out), "--resume", "--config", "demo"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "--out", str(out), "--set", "model.nope=1"]) == 2
    assert "model.nope" in capsys.readouterr().err
    assert main(["train", "--out", str(out), "--config", "nonexistent"]) == 2


def test_stage_with_dcn_is_four_booleans_from_json(tmp_path):
    conf = load_config("demo", ["model.depth=50", "model.stage_with_dcn=[false, false, true, true]"])
    assert conf.model.stage_with_dcn == (False, False, True, True)
    assert load_config(save_config(conf, tmp_path / "dcn.json")).model == conf.model
    for bad, message in (
        ("[true, true]", "stage_with_dcn: expected a list of 4 bool"),
        ("[1, 0, 0, 0]", "stage_with_dcn"),
    ):
        with pytest.raises(ValueError, match=message):
            load_config("demo", [f"model.stage_with_dcn={bad}"])
    with pytest.raises(ValueError, match="ResNet-50/101"):
        load_config("demo", ["model.stage_with_dcn=[false, false, true, true]"])  # the demo's ResNet-18


def test_devices_and_normalizations_are_checked_by_name():
    with pytest.raises(ValueError, match="run.device: expected one of"):
        load_config("demo", ["run.device=tpu"])
    with pytest.raises(ValueError, match="model.normalization: expected one of"):
        load_config("demo", ["model.normalization=bgr"])
    assert load_config("demo", ["model.normalization=dd3d"]).model.normalization == "dd3d"


# ------------------------------------------------------------------------------------- threads, bounds


def test_threads_zero_is_every_core_the_process_may_use_whatever_the_load(monkeypatch):
    from detr3d.config import threads_to_use

    cores = len(os.sched_getaffinity(0))
    monkeypatch.setattr(os, "getloadavg", lambda: (64.0, 64.0, 64.0), raising=False)  # a busy machine
    assert threads_to_use(0, "run.threads") == cores
    assert threads_to_use(cores, "run.threads") == cores and threads_to_use(1, "run.threads") == 1
    for bad in (-1, cores + 1, 2**70, 1.5, True, "2"):
        with pytest.raises(ValueError, match=rf"^--threads: expected 0 \(all {cores} usable cores\)"):
            threads_to_use(bad, "--threads")
    assert load_config("demo", ["run.threads=0"]).run.threads == 0  # kept as asked: portable
    with pytest.raises(ValueError, match=rf"^run\.threads: expected .* from 1 to {cores}, got {cores + 1}$"):
        load_config("demo", [f"run.threads={cores + 1}"])


def test_under_torchrun_the_local_ranks_share_the_cores(monkeypatch):
    from detr3d.config import threads_to_use, usable_cores

    cores = len(os.sched_getaffinity(0))
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert usable_cores() == threads_to_use(0, "--threads") == max(1, cores // 2)
    with pytest.raises(ValueError, match="--threads: expected"):
        threads_to_use(max(1, cores // 2) + 1, "--threads")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "two")
    with pytest.raises(ValueError, match="environment variable LOCAL_WORLD_SIZE: expected a positive int"):
        usable_cores()


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("data.image_scale=1e308", r"data\.image_scale: expected a number in \(0, 1\] .*, got 1e\+308$"),
        ("data.image_scale=100", r"data\.image_scale: expected a number in \(0, 1\]"),
        ("data.image_scale=1e-9", r"data\.image_scale: 1e-09 gives an empty image"),
        (
            f"data.image_scale=1{'0' * 400}",
            r"data\.image_scale: expected float or null, got an int of magnitude",
        ),
        ("train.seed=99999999999999999999", r"train\.seed: expected an int of at most 64 bits"),
        (f"train.seed={2**63}", r"train\.seed: expected an int of at most 64 bits"),
        ("train.seed=-1", r"train\.seed: expected an int in 0 \.\. 2\*\*63 - 1, got -1$"),
        (
            f"train.lr=1{'0' * 400}",
            r"^train\.lr: expected float, got an int of magnitude ~10\*\*400, too large",
        ),
        (
            f"train.seed={'9' * 5000}",
            r"^train\.seed: expected a value of its type, got a 5000-character number$",
        ),
        ('run.out=""', r"^run\.out: expected a folder path \(an empty one would be the current folder\)"),
    ],
)
def test_out_of_range_values_name_the_key_in_one_bounded_line(override, message):
    with pytest.raises(ValueError, match=message) as err:
        load_config("demo", [override])
    assert len(str(err.value)) < 300 and "\n" not in str(err.value)


def test_the_largest_values_in_range_are_accepted():
    conf = load_config("demo", ["data.image_scale=1", f"train.seed={2**63 - 1}"])
    assert conf.data.image_scale == 1.0 and conf.train.seed == 2**63 - 1
    with pytest.raises(ValueError, match=r"^seed: expected an int in 0 \.\. 2\*\*63 - 1, got an int of"):
        TrainConfig(seed=10**400)  # built directly, not from JSON: the dataclass's own check
    with pytest.raises(ValueError, match=r"^dropout: expected a number in \[0, 1\), got an int of magnitude"):
        ModelConfig(dropout=10**400)
