"""The command line never writes over what a user recorded or made, and refuses bad arguments before
it starts: a usage error or a ``glassnav: error:`` naming the input, exit code 2, no traceback."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from glassnav.cli import main
from glassnav.sim.library import builtin
from glassnav.sim.simulate import simulate_session

REPO = Path(__file__).resolve().parents[1]


def _files(root: Path) -> dict:
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return simulate_session(builtin("pane_room"), tmp_path_factory.mktemp("rec") / "s", size=(80, 60), max_frames=3)


def test_replay_never_writes_into_the_recording(session, capsys):
    before = _files(session)
    for out in (session, session / "gt", session / "maps" / "new"):
        assert main(["-q", "replay", str(session), "--out", str(out), "--model", "none"]) == 2
        assert "inside the recording" in capsys.readouterr().err
    assert _files(session) == before


def test_replay_rrd_must_be_an_rrd_and_is_opened_only_for_a_readable_recording(session, tmp_path, capsys):
    before = _files(session)
    keep = tmp_path / "keep.rrd"
    keep.write_bytes(b"an earlier recording")
    assert main(["-q", "replay", str(session), "--out", str(session / "maps"), "--rrd", str(keep)]) == 2
    assert keep.read_bytes() == b"an earlier recording"  # refused before the .rrd was opened
    assert main(["-q", "replay", str(session), "--out", str(tmp_path / "o"), "--rrd", str(session / "r.rrd")]) == 2
    assert "--rrd" in capsys.readouterr().err and not (session / "r.rrd").exists()
    assert main(["-q", "replay", str(session), "--out", str(tmp_path / "o"), "--rrd", str(session / "frames.csv")]) == 2
    assert "ending in .rrd" in capsys.readouterr().err
    assert main(["-q", "replay", str(tmp_path / "nosuch"), "--out", str(tmp_path / "o"), "--rrd", str(keep)]) == 2
    assert keep.read_bytes() == b"an earlier recording" and _files(session) == before


def test_export_onnx_never_writes_over_its_weights(tmp_path, capsys):
    weights = tmp_path / "m.safetensors"
    shutil.copy(REPO / "models" / "glassformer_b0_fast.safetensors", weights)
    before = weights.read_bytes()
    for out in (weights, tmp_path / "m.json", tmp_path):
        assert main(["-q", "export-onnx", str(weights), "--out", str(out)]) == 2
        assert "ending in .onnx" in capsys.readouterr().err
    assert weights.read_bytes() == before and not list(tmp_path.glob(".*tmp"))


def test_train_never_writes_over_a_run(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "best.safetensors").write_bytes(b"the best weights so far")
    assert main(["-q", "train", str(tmp_path / "data"), "--out", str(run)]) == 2
    assert "holds a training run (best.safetensors)" in capsys.readouterr().err
    assert main(["-q", "train", str(tmp_path / "data"), "--out", str(run), "--resume"]) == 2
    assert "no last.pt to resume from" in capsys.readouterr().err
    assert (run / "best.safetensors").read_bytes() == b"the best weights so far"


def test_simulate_never_renders_over_a_dataset(tmp_path, capsys):
    root = tmp_path / "d"
    args = ["-q", "simulate", "--dataset", str(root), "--no-builtin", "--generated", "1", "--frames", "1",
            "--size", "64x48", "--splits", "train"]
    assert main(args) == 0
    before = _files(root)
    assert json.loads((root / "manifest.json").read_text())["frames"]
    assert main(args) == 2
    assert "already holds a dataset" in capsys.readouterr().err
    assert _files(root) == before
    assert main(["-q", "simulate", "--dataset", str(tmp_path / "e"), "--no-builtin", "--generated", "0"]) == 2
    assert "no scenes to render" in capsys.readouterr().err
    own = tmp_path / "own" / "train" / "images"  # the reference layout without a manifest: a user's own frames
    own.mkdir(parents=True)
    (own / "real_0001.png").write_bytes(b"a user's frame")
    assert main(args[:3] + [str(tmp_path / "own")] + args[4:]) == 2
    assert "already holds a dataset" in capsys.readouterr().err and not (tmp_path / "own" / "manifest.json").exists()


def test_a_path_the_command_cannot_use_is_named(tmp_path, capsys):
    (tmp_path / "afile").write_text("not a folder")
    assert main(["-q", "simulate", "pane_room", str(tmp_path / "afile" / "s"), "--size", "64x48"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("glassnav: error: ") and "afile" in err and "Not a directory" in err


@pytest.mark.parametrize("args", [
    ["simulate", "pane_room", "x", "--frames", "-3"],
    ["simulate", "--dataset", "x", "--frames", "0"],
    ["simulate", "--dataset", "x", "--workers", "0"],
    ["simulate", "--dataset", "x", "--generated", "-1"],
    ["demo", "--frames", "-1"],
    ["replay", "s", "--out", "o", "--checkpoint-every", "-1"],
    ["replay", "s", "--out", "o", "--sync-tolerance-ms", "inf"],
    ["replay", "s", "--out", "o", "--pose-tolerance-ms", "-5"],
    ["record", "o", "--frames", "0"],
    ["record", "o", "--fps", "0"],
    ["record", "o", "--seconds", "nan"],
    ["radar", "f.h5", "--min-range", "nan"],
    ["evaluate", "d", "--batch-size", "0"],
    ["evaluate", "d", "--threads", "-1"],
    ["train", "d", "--num-workers", "-1"],
    ["bench", "--repeats", "0"],
    ["bench", "--frames", "1"],
])
def test_bad_numbers_are_usage_errors(args, capsys):
    with pytest.raises(SystemExit) as info:
        main(args)
    assert info.value.code == 2
    assert f"argument {args[-2]}: expected" in capsys.readouterr().err


def test_evaluate_thresholds_are_probabilities(tmp_path, capsys):
    assert main(["-q", "evaluate", str(tmp_path), "--thresholds", "0.5,1.5"]) == 2
    assert "--thresholds: expected probabilities in [0, 1], got '1.5'" in capsys.readouterr().err


def test_other_arguments_are_named_when_refused(tmp_path, capsys):
    assert main(["-q", "simulate", "pane_room", str(tmp_path / "s"), "--size", "100000x100000"]) == 2
    assert "--size 100000x100000: expected at most 8192 pixels a side" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
    assert main(["-q", "evaluate-map", str(tmp_path / "nosuch"), "pane_room"]) == 2
    assert "nosuch: no such replay output folder or map file" in capsys.readouterr().err
    assert main(["-q", "evaluate", str(tmp_path / "nosuch"), "--model", "a=x.pt", "--model", "a=y.pt"]) == 2
    assert "the name 'a' is given twice" in capsys.readouterr().err
    assert main(["-q", "evaluate", str(tmp_path / "nosuch")]) == 2
    assert "nosuch: no such dataset folder" in capsys.readouterr().err


def test_scoring_against_another_scene_and_an_empty_split_are_warned_about(session, tmp_path, caplog):
    import logging

    from glassnav.evaluation import evaluate_map
    from glassnav.replay import replay
    from glassnav.config import GlassnavConfig, ModelConfig
    from glassnav.sim.dataset import simulate_dataset
    from glassnav.sim.library import generate

    replay(session, tmp_path / "out", config=GlassnavConfig(model=ModelConfig(path="none")), progress=False)
    with caplog.at_level(logging.WARNING, logger="glassnav"):
        evaluate_map(tmp_path / "out", "pane_room")
        assert not caplog.records
        evaluate_map(tmp_path / "out", "glass_door_corridor")
        simulate_dataset(tmp_path / "d", [generate(1)], frames_per_scene=1, size=(64, 48), lightings=("daylight",))
    messages = [r.getMessage() for r in caplog.records]
    assert any("simulated from scene 'pane_room', not 'glass_door_corridor'" in m for m in messages)
    assert any("no scene falls in val/test (1 scene(s) in all" in m for m in messages)


def test_replay_never_writes_into_a_bag_folder_given_its_storage_file(tmp_path):
    from glassnav.errors import InputError
    from glassnav.replay import replay
    from tests.test_rosbag import standard_bag

    folder = standard_bag(3).write(tmp_path / "bag")
    storage = next(p for p in sorted(Path(folder).iterdir()) if p.suffix in (".mcap", ".db3"))
    before = _files(Path(folder))
    with pytest.raises(InputError, match="inside the recording"):
        replay(storage, folder, progress=False)
    assert _files(Path(folder)) == before


USER_CONFIG = '{"grid": {"resolution_m": 0.1}}\n'


@pytest.mark.parametrize("name", ["config.json", "summary.json", "map.yaml", "costmap.yaml", "glass_mask.yaml"])
def test_replay_refuses_a_config_file_it_would_write_over_before_any_work(tmp_path, name):
    from glassnav.config import GlassnavConfig
    from glassnav.errors import InputError
    from glassnav.replay import replay

    out = tmp_path / "out"
    out.mkdir()
    (out / name).write_text(USER_CONFIG)
    (tmp_path / "link.json").symlink_to(out / name)  # a link to the file replay would replace
    for given in (out / name, tmp_path / "out" / ".." / "out" / name, tmp_path / "link.json"):
        with pytest.raises(InputError) as info:  # before the recording is opened: it does not exist
            replay(tmp_path / "nosuch", out, config=GlassnavConfig.from_file(given), config_path=given,
                   progress=False)
        assert str(info.value).startswith(f"--config {given}: the replay into --out {out} writes "
                                          f"{out.resolve() / name} over it")
    assert _files(out) == {Path(name): USER_CONFIG.encode()}


def test_replay_refuses_a_bag_calibration_file_it_would_write_over(tmp_path, capsys):
    from tests.test_rosbag import standard_bag

    bag = standard_bag(2).write(tmp_path / "bag")
    out = tmp_path / "out"
    out.mkdir()
    (out / "config.json").write_text('{"radar": {"profile": 3}}\n')
    assert main(["-q", "replay", str(bag), "--out", str(out), "--calibration", str(out / "config.json"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"--calibration {out / 'config.json'}: the replay into --out {out} writes" in err
    assert _files(out) == {Path("config.json"): b'{"radar": {"profile": 3}}\n'}


def test_glassnav_replay_never_writes_over_its_config(session, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "config.json").write_text(USER_CONFIG)
    assert main(["-q", "replay", str(session), "--out", str(out), "--config", str(out / "config.json"),
                 "--model", "none", "--no-progress"]) == 2
    assert "--config" in capsys.readouterr().err and _files(out) == {Path("config.json"): USER_CONFIG.encode()}


def test_replay_output_names_hold_every_file_a_replay_writes(session, tmp_path):
    from glassnav.config import GlassnavConfig, ModelConfig
    from glassnav.replay import OUTPUT_NAMES, replay

    config = GlassnavConfig(model=ModelConfig(path="none"), maps="both")
    for maps in ("both", "3d"):
        out = tmp_path / maps
        replay(session, out, config=dataclasses.replace(config, maps=maps), progress=False, checkpoint_every=1)
        written = {p.name for p in out.iterdir()}
        assert {"config.json", "summary.json", "checkpoint.npz"} <= written <= set(OUTPUT_NAMES)
