"""The ``glassnav`` command line: ``demo``, ``replay``, ``simulate``, ``train``, ``evaluate``,
``export-onnx`` and ``bench``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from pathlib import Path

from glassnav.config import _cli_number, non_negative_int, positive_float, positive_int
from glassnav.errors import GlassnavError

ALL_SPLITS = "train,val,test"  # simulate --splits: every split (glassnav.sim.dataset.SPLITS)
at_least_two = _cli_number(int, lambda v: v >= 2, "an integer >= 2")  # bench --frames: timings need two
DEMO_MARK = "made-by-glassnav-demo"  # in the session a demo simulated: only such a session is replaced


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = _parser(next((a for a in argv if not a.startswith("-")), None))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="glassnav: %(message)s")
    try:
        return args.func(args)
    except GlassnavError as exc:
        print(f"glassnav: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of stdout went away (`glassnav radar FILE | head`): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit flush cannot fail again
        return 0
    except OSError as exc:  # a path the command cannot use (a file where a folder must be, no permission, ...)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"glassnav: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print("glassnav: error: not enough memory for this command (smaller images or fewer frames?)",
              file=sys.stderr)
        return 2


def _parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; ``command`` (the first word given) decides which heavy subcommands
    (train, evaluate: they import torch) get their full arguments."""
    parser = argparse.ArgumentParser(prog="glassnav", description="Glass-aware occupancy maps from RGB-D and radar.")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(required=True, metavar="COMMAND")

    p = sub.add_parser("replay", help="build maps from a recording (session folder or ROS 2 bag)")
    p.add_argument("session", metavar="RECORDING",
                   help="a session folder (session.json + frames.csv), a ROS 2 bag folder (metadata.yaml), "
                        "a .db3 or an .mcap file")
    p.add_argument("--reader", choices=("session", "rosbag"), help="force a reader (default: guessed from the path)")
    p.add_argument("--out", required=True, help="output folder for the maps, config.json and summary.json")
    p.add_argument("--config", help="JSON or YAML file with configuration overrides")
    p.add_argument("--no-glass", action="store_true", help="depth-only baseline: glass handling off")
    p.add_argument("--model", help="segmentation weights, 'default' (the shipped model) or 'none' (radar prior only)")
    p.add_argument("--strict", action="store_true", help="stop at the first bad frame instead of skipping it")
    p.add_argument("--maps", choices=("2d", "3d", "both"), help="maps to build (default: the config's, 2d)")
    p.add_argument("--tracking", action=argparse.BooleanOptionalAction, default=None,
                   help="track panes over time (config.tracking, on by default)")
    p.add_argument("--checkpoint-every", type=non_negative_int, default=0, metavar="N",
                   help="save the map state to OUT/checkpoint.npz every N frames (and on Ctrl-C)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz")
    p.add_argument("--rerun", action="store_true", help="open a rerun viewer and log every frame to it")
    p.add_argument("--rrd", help="save a rerun recording to this file instead (headless machines)")
    p.add_argument("--no-progress", action="store_true")
    from glassnav.readers import rosbag

    rosbag.add_arguments(p)
    p.set_defaults(func=_replay)

    p = sub.add_parser("evaluate-map", help="score a replay's map against the scene it was simulated from")
    from glassnav import evaluation

    evaluation.add_arguments(p)
    p.set_defaults(func=evaluation.run)

    p = sub.add_parser("radar", help="print every frame's peaks of an Acconeer A121 .h5 recording")
    from glassnav.sensors import acconeer_h5

    acconeer_h5.add_arguments(p)
    p.set_defaults(func=acconeer_h5.run)

    p = sub.add_parser("record", help="record the live RealSense and XM125 into a session folder")
    p.add_argument("out", help="new session folder")
    p.add_argument("--radar-port", help="XM125 serial port (e.g. /dev/ttyUSB0); see --list-ports")
    p.add_argument("--radar-usb", action="store_true", help="XM125 over USB instead of a serial port")
    p.add_argument("--radar-mock", action="store_true", help="the client's mock radar (no hardware)")
    p.add_argument("--radar-config", help="A121 session config JSON (default: the paper's, shipped)")
    p.add_argument("--camera-serial", help="RealSense serial number (default: the first camera)")
    p.add_argument("--camera-playback", help="play a RealSense SDK recording instead of a live camera")
    p.add_argument("--size", default="640x480", help="colour and depth size WxH (default: %(default)s)")
    p.add_argument("--fps", type=positive_int, default=30)
    p.add_argument("--frames", type=positive_int, help="stop after this many frames")
    p.add_argument("--seconds", type=positive_float, help="stop after this many seconds")
    p.add_argument("--max-radar-age-ms", type=positive_float, default=100.0,
                   help="pair a camera frame only with a radar frame this recent (default: %(default)s)")
    p.add_argument("--list-ports", action="store_true", help="list serial ports and RealSense cameras, then exit")
    p.set_defaults(func=_record)

    p = sub.add_parser("demo", help="simulate a built-in glass scene, map it with and without glassnav, compare")
    p.add_argument("--out", default="glassnav-demo", help="folder for the session and the maps")
    p.add_argument("--scene", default=None, help="built-in scene name or scene file (default: %(default)s)")
    p.add_argument("--frames", type=positive_int, default=100, help="at most this many frames of the trajectory")
    p.set_defaults(func=_demo)

    p = sub.add_parser("simulate", help="render a scene into a session, or many scenes into a training set")
    p.add_argument("scene", nargs="?", help="scene file (.json) or built-in scene name")
    p.add_argument("out", nargs="?", help="session folder to write")
    p.add_argument("--dataset", metavar="ROOT", help="write a training set in the reference layout instead")
    p.add_argument("--generated", type=non_negative_int, default=24, help="with --dataset: random scenes besides the built-ins")
    p.add_argument("--frames", type=positive_int, default=None, help="at most this many frames (per scene and lighting)")
    p.add_argument("--size", default=None, help="image size WxH, e.g. 320x240 (default: the scene's camera)")
    p.add_argument("--lighting", default=None, help="override the scene's lighting")
    p.add_argument("--seed", type=non_negative_int, default=0, help="with --dataset: seed of the generator and the splits")
    p.add_argument("--no-builtin", action="store_true", help="with --dataset: generated scenes only")
    p.add_argument("--workers", type=positive_int, default=1, help="with --dataset: render scenes in this many processes")
    p.add_argument("--views", choices=("trajectory", "facing"), default="trajectory",
                   help="with --dataset: frames along each trajectory, or standing in front of the panes "
                        "facing them, as the paper's capture (default: %(default)s)")
    p.add_argument("--splits", default=ALL_SPLITS,
                   help="with --dataset: comma list of the splits to render (default: %(default)s)")
    p.add_argument("--list", action="store_true", help="list the built-in scenes")
    p.set_defaults(func=_simulate)

    p = sub.add_parser("train", help="train GlassFormer (or the RGB-only baseline) on a dataset in the reference layout")
    _lazy_arguments(p, "glassnav.model.train", command == "train")

    p = sub.add_parser("evaluate", help="the paper's table for models and the radar overlay on a test split")
    _lazy_arguments(p, "glassnav.model.evaluate", command == "evaluate")

    p = sub.add_parser("export-onnx", help="export a model file to ONNX beside it, checked against PyTorch")
    p.add_argument("model", help="a .safetensors model (with its .json card) or an original .pt")
    p.add_argument("--out", help="ONNX file (default: beside the model)")
    p.set_defaults(func=_export_onnx)

    p = sub.add_parser("bench", help="time the update stage by stage beside OctoMap, and the simulator")
    p.add_argument("--frames", type=at_least_two, default=12, help="frames per timing (at least 2)")
    p.add_argument("--repeats", type=positive_int, default=10)
    p.add_argument("--only", choices=("core", "model", "tracking", "maps", "scale", "render"), help="run one part only")
    p.add_argument("--out", help="Markdown file whose sections to rewrite (e.g. docs/benchmarks.md); figures go "
                   "into a figures/ folder beside it")
    p.add_argument("--scenes", help="maps: comma list of scenes: built-in names, generated_<seed> or scene "
                   "files (default: every built-in)")
    p.add_argument("--max-frames", type=positive_int, help="maps: at most this many frames per scene")
    p.set_defaults(func=_bench)
    return parser


def _lazy_arguments(parser: argparse.ArgumentParser, module: str, wanted: bool) -> None:
    """Arguments and entry point of a heavy subcommand, imported only when that command is run."""
    if not wanted:
        parser.set_defaults(func=lambda args: 2)
        return
    import importlib

    mod = importlib.import_module(module)
    mod.add_arguments(parser)
    parser.set_defaults(func=mod.run)


def _export_onnx(args) -> int:
    from glassnav.segmenter import export_onnx

    out, diff = export_onnx(args.model, args.out)
    print(f"wrote {out} (max abs logit difference to PyTorch {diff:.1e})")
    return 0


def _load_config(path: str | None):
    from glassnav.config import GlassnavConfig

    return GlassnavConfig.from_file(path) if path else GlassnavConfig()


def _replay(args) -> int:
    from glassnav.replay import replay

    config = _load_config(args.config)
    if args.model:
        config = dataclasses.replace(config, model=dataclasses.replace(config.model, path=args.model))
    if args.maps:
        config = dataclasses.replace(config, maps=args.maps)
    if args.tracking is not None:
        config = dataclasses.replace(config, tracking=args.tracking)
    visualizer = None
    if args.rrd:
        from glassnav.exports import check_output_file

        check_output_file(args.rrd, ".rrd", "--rrd")
    from glassnav.readers import guess_reader, open_recording, rosbag
    from glassnav.replay import check_outside_recording

    kind = args.reader or guess_reader(args.session)
    options = rosbag.options_from_args(args)
    if options and kind != "rosbag":
        raise GlassnavError(f"{args.session}: the ROS 2 bag options ({', '.join(sorted(options))}) apply to bags "
                            f"only; this is read as a {kind}")
    recording = open_recording(args.session, reader=kind, **options)
    for name, path in (("--out", args.out), ("--rrd", args.rrd)):
        if path:
            check_outside_recording(recording.path, path, name)
    if args.rerun or args.rrd:  # opened only once the recording reads and no output lies inside it
        from glassnav.viz import make_visualizer

        # Replay is not a live loop: log every frame (no throttle) so the recording is complete; the
        # maps, the heaviest part, every 5th frame.
        visualizer = make_visualizer(rerun=args.rerun and not args.rrd, rrd=args.rrd, max_rate_hz=0,
                                     maps_every_logged=5)
    try:
        summary = replay(recording, args.out, config=config, no_glass=args.no_glass, strict=args.strict,
                         progress=not (args.no_progress or args.quiet), visualizer=visualizer,
                         checkpoint_every=args.checkpoint_every, resume=args.resume, config_path=args.config)
    finally:
        if visualizer is not None:
            visualizer.close()
    c, v = summary.cells, summary.voxels
    maps = [f"{c['occupied']} occupied cells ({c['glass']} glass), {c['free']} free"] if c else []
    maps += [f"{v['occupied']} occupied voxels ({v['glass']} glass)"] if v else []
    timing = f"median update {_total(summary.timing_ms):.1f} ms" if summary.timing_ms else "no frame timed"
    print(f"{summary.integrated}/{summary.frames} frames integrated, {len(summary.skipped)} skipped; "
          f"{'; '.join(maps + [timing])}")
    written = sorted(Path(p).name for p in summary.outputs.values())
    print(f"wrote into {args.out}: {', '.join(written)}")
    return 0


def _record(args) -> int:
    from glassnav.config import parse_size
    from glassnav.record import record
    from glassnav.sensors.realsense import RealSenseCamera, list_devices
    from glassnav.sensors.xm125 import XM125Radar, list_ports

    if args.list_ports:
        for port in list_ports():
            print(f"serial: {port}")
        for device in list_devices():
            print(f"realsense: {device}")
        return 0
    width, height = parse_size(args.size)
    with XM125Radar(config_path=args.radar_config, serial_port=args.radar_port, usb_device=args.radar_usb or None,
                    mock=args.radar_mock) as radar, \
            RealSenseCamera(width=width, height=height, fps=args.fps, serial=args.camera_serial,
                            playback=args.camera_playback) as camera:
        summary = record(args.out, camera, radar, max_frames=args.frames, max_seconds=args.seconds,
                         max_radar_age_ms=args.max_radar_age_ms)
    print(f"{summary.frames} frames written to {args.out} ({summary.camera_frames} camera frames, "
          f"{summary.no_radar} without a recent radar frame, {summary.out_of_order} stamped out of order, "
          f"{summary.radar_untrusted} with untrusted radar); "
          f"stopped by {summary.stopped_by}")
    return 0


def _total(timing: dict) -> float:
    return sum(v["median"] for v in timing.values())


def _demo(args) -> int:
    from glassnav.exports import load_map
    from glassnav.metrics import false_obstacle_share, glass_recall
    from glassnav.replay import replay
    from glassnav.sim.library import DEMO_SCENE, resolve
    from glassnav.sim.simulate import simulate_session

    out = Path(args.out)
    scene = resolve(args.scene or DEMO_SCENE)
    session = out / "session"
    if session.exists():
        if not _made_by_demo(out):
            raise GlassnavError(f"--out {out}: {session} exists and is not a session an earlier demo made; "
                                f"choose another --out (a demo only replaces its own session)")
        import shutil

        shutil.rmtree(session)
    print(f"simulating scene '{scene.name}' ({scene.lighting}), at most {args.frames} frames -> {session}")
    session.mkdir(parents=True)
    (session / DEMO_MARK).write_text("made by glassnav demo: the next demo into this folder replaces it\n")
    simulate_session(scene, session, max_frames=args.frames, progress=not args.quiet)
    truth = load_map(session / "gt" / "map.npz")
    rows = []
    for name, no_glass in (("glassnav", False), ("depth-only", True)):
        summary = replay(session, out / name, no_glass=no_glass, progress=not args.quiet)
        grid = load_map(out / name / "map.npz")
        rows.append((name, glass_recall(truth, grid), false_obstacle_share(truth, grid), _total(summary.timing_ms)))
    print(f"\n{'map':<12}{'glass held occupied':>20}{'false obstacles':>17}{'update ms':>11}")
    for name, (held, _, _), false, ms in rows:
        print(f"{name:<12}{held:>20.1%}{false:>17.2%}{ms:>11.1f}")
    print(f"(of the scene's {rows[0][1][2]} glass cells, within one cell; false obstacles: occupied cells more "
          "than a cell from any real one, over the observed free space)")
    print(f"\nnav2 maps: {out}/glassnav/map.yaml (glass kept) and {out}/depth-only/map.yaml (glass cleared)")
    return 0


def _made_by_demo(out: Path) -> bool:
    """Whether ``out/session`` is a demo's: it carries the demo's mark, or (a demo of an earlier version)
    it is a simulated session (gt/scene.json) that ``out/glassnav/summary.json`` names as replayed."""
    session = out / "session"
    if (session / DEMO_MARK).is_file():
        return True
    try:
        replayed = json.loads((out / "glassnav" / "summary.json").read_text()).get("session")
        return (session / "gt" / "scene.json").is_file() and Path(replayed).resolve() == session.resolve()
    except (OSError, ValueError, TypeError, AttributeError):
        return False


def _simulate(args) -> int:
    from glassnav.sim import library

    if args.list:
        for name in library.builtin_names():
            s = library.builtin(name)
            print(f"{name:<22} {s.lighting:<9} {len(s.walls)} walls, {len(s.glass)} panes, {len(s.boxes)} boxes")
        return 0
    from glassnav.config import parse_size
    from glassnav.session import MAX_IMAGE_SIDE

    size = parse_size(args.size) if args.size else None
    if size is not None and max(size) > MAX_IMAGE_SIDE:
        raise GlassnavError(f"--size {args.size}: expected at most {MAX_IMAGE_SIDE} pixels a side (what a session "
                            f"reader takes)")
    if args.dataset:
        from glassnav.sim.dataset import simulate_dataset

        scenes = [] if args.no_builtin else [library.builtin(n) for n in library.builtin_names()]
        scenes += [library.generate(args.seed * 100_000 + i) for i in range(args.generated)]
        root = simulate_dataset(args.dataset, scenes, frames_per_scene=args.frames or 20, size=size,
                                seed=args.seed, progress=not args.quiet, workers=args.workers, views=args.views,
                                splits=tuple(s.strip() for s in args.splits.split(",") if s.strip()))
        print(f"wrote {root}/{{{args.splits}}}/{{images,radar_mask,gt_masks,depth}} and {root}/manifest.json")
        return 0
    if args.views != "trajectory" or args.splits != ALL_SPLITS:
        raise GlassnavError("simulate: --views and --splits need --dataset ROOT (a session follows the trajectory)")
    if not (args.scene and args.out):
        raise GlassnavError("simulate needs SCENE and OUT (or --dataset ROOT, or --list)")
    from glassnav.sim.simulate import simulate_session

    scene = library.resolve(args.scene)
    if args.lighting:
        scene = scene.with_lighting(args.lighting)
    out = simulate_session(scene, args.out, size=size, max_frames=args.frames, progress=not args.quiet)
    print(f"wrote session {out} ({len(list((out / 'rgb').glob('*.png')))} frames) with gt/ ground truth")
    return 0


def _bench(args) -> int:
    from glassnav.bench import run

    scenes = args.scenes.split(",") if args.scenes else None
    print(run(args.out, args.frames, args.repeats, args.only or "all", scenes=scenes, max_frames=args.max_frames))
    return 0


if __name__ == "__main__":
    sys.exit(main())
