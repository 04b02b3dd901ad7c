"""``glassnav bench``: per-stage cost of the non-network update on 640 x 480 frames, and OctoMap's
``insertPointCloud`` of the same frames at the same resolution, measured in one run.

Writes a Markdown section (the command, machine, date, figures) to stdout or a file.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from glassnav.config import GlassnavConfig, ModelConfig
from glassnav.geometry import depth_points_world
from glassnav.glass_costmap import GlassCostmap
from glassnav.session import Session
from glassnav.sim.simulate import simulate_session

STAGES = ("validate", "radar", "prior", "segment", "glass_points", "tracking", "scan", "grid")


def bench_scene(frames: int):
    """The built-in pane_room, driven past the pane in ``frames`` frames."""
    from glassnav.sim.library import builtin
    from glassnav.sim.scene import Trajectory

    return dataclasses.replace(builtin("pane_room"),
                               trajectory=Trajectory(((0.5, -0.8, 0.0), (0.5, 0.8, 0.0)), 0.5, (frames - 1) / 3.2))


def bench_core(frames: int = 12, repeats: int = 10) -> dict:
    """Time ``GlassCostmap.update`` stage by stage and OctoMap on the same frames: OctoMap given each
    frame's whole cloud (every depth pixel, as it is usually fed) and the pixels glassnav's scan reads
    (every ``grid.depth_stride``-th row and column)."""
    with tempfile.TemporaryDirectory() as tmp:
        session = Session.open(simulate_session(bench_scene(frames), Path(tmp) / "bench"))
        data = [session[i] for i in range(len(session))]
        config = session.apply_to(GlassnavConfig(model=ModelConfig(path="none")))
    costmap = GlassCostmap(config)
    laps: dict[str, list[float]] = {s: [] for s in STAGES}
    totals = []
    for _ in range(repeats):
        for f in data:
            t0 = time.perf_counter()
            result = costmap.update(f.rgb, f.depth, f.radar, f.world_from_base)
            totals.append((time.perf_counter() - t0) * 1e3)
            for stage, ms in result.timings_ms.items():
                laps[stage].append(ms)
    out = {"frames": len(data), "updates": len(totals), "image": f"{config.camera.width}x{config.camera.height}",
           "stage_ms": {s: float(np.median(v)) for s, v in laps.items()},
           "update_ms": float(np.median(totals)), "update_p95_ms": float(np.percentile(totals, 95))}
    out["octomap"] = _bench_octomap(data, config, stride=1)
    if out["octomap"]:
        out["octomap_ratio"] = out["octomap"]["insert_ms"] / out["update_ms"]
        out["octomap_strided"] = _bench_octomap(data, config, stride=config.grid.depth_stride)
        out["octomap_strided_ratio"] = out["octomap_strided"]["insert_ms"] / out["update_ms"]
    return out


def _time_ms(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def bench_model(frames: int = 12, repeats: int = 10, threads: int = 2) -> dict:
    """Network speeds (default model in PyTorch and ONNX Runtime, the reference B2 graph at 402 x 402)
    and the whole update with the default model, all in one run."""
    import torch

    from glassnav.model import create_model
    from glassnav.segmenter import DEFAULT_MODEL, Segmenter, SegmenterConfig, resolve_model_path

    torch.set_num_threads(threads)
    out: dict = {"threads": threads}
    shipped = resolve_model_path("default")
    if shipped is not None:
        segmenter = Segmenter.from_file(shipped, SegmenterConfig(threads=threads))
        out["default_weights"] = str(shipped.name)
    else:
        model = create_model(DEFAULT_MODEL)
        segmenter = Segmenter(model, model.default_card, SegmenterConfig(threads=threads))
        out["default_weights"] = "untrained (no shipped weights found)"
    h, w = segmenter.card["input_size"]
    rgb_t = torch.rand(1, 3, h, w)
    mask_t = (torch.rand(1, 1, h, w) > 0.5).float()
    with torch.inference_mode():
        out["default_torch_ms"] = _time_ms(lambda: segmenter._model(rgb_t, mask_t), repeats)
        segmenter._model.head_before_resize = False  # the same weights, the decoder as published
        out["default_published_ms"] = _time_ms(lambda: segmenter._model(rgb_t, mask_t), repeats)
        segmenter._model.head_before_resize = True
    out["default_input"] = [h, w]
    onnx_dir = tempfile.TemporaryDirectory()
    onnx_segmenter = None
    try:
        from glassnav.segmenter import _onnx_session, export_graph

        onnx_path = export_graph(segmenter._model, rgb_t, mask_t, Path(onnx_dir.name) / "m.onnx")
        session = _onnx_session(onnx_path, threads)
        feeds = {"rgb": rgb_t.numpy(), "radar_mask": mask_t.numpy()}
        out["default_onnx_ms"] = _time_ms(lambda: session.run(None, feeds), repeats)
        onnx_segmenter = Segmenter(segmenter._model, segmenter.card,
                                   SegmenterConfig(backend="onnx", threads=threads), onnx_path=onnx_path)
    except ImportError:
        out["default_onnx_ms"] = None
    reference = create_model("glassformer_b2", head_before_resize=False).eval()
    rgb402, mask402 = torch.rand(1, 3, 402, 402), (torch.rand(1, 1, 402, 402) > 0.5).float()
    with torch.inference_mode():
        out["reference_b2_ms"] = _time_ms(lambda: reference(rgb402, mask402), max(3, repeats // 3), warmup=1)
        reference.head_before_resize = True
        out["b2_collapsed_ms"] = _time_ms(lambda: reference(rgb402, mask402), max(3, repeats // 3), warmup=1)
    # The whole update on 640 x 480 frames with the default model.
    with tempfile.TemporaryDirectory() as tmp:
        session = Session.open(simulate_session(bench_scene(frames), Path(tmp) / "bench"))
        data = [session[i] for i in range(len(session))]
        config = session.apply_to(GlassnavConfig(model=ModelConfig(path="none")))
    out["update_ms"], out["segment_ms"] = _whole_update_ms(GlassCostmap(config, segmenter=segmenter), data,
                                                           max(1, repeats // 5))
    out["update_hz"] = 1e3 / out["update_ms"]
    if onnx_segmenter is not None:
        out["update_onnx_ms"], _ = _whole_update_ms(GlassCostmap(config, segmenter=onnx_segmenter), data,
                                                    max(1, repeats // 5))
    onnx_dir.cleanup()
    return out


def _whole_update_ms(costmap: GlassCostmap, data: list, rounds: int) -> tuple[float, float]:
    """Median ms of the whole update and of its segment stage over ``rounds`` passes of ``data``."""
    totals, seg = [], []
    for _ in range(rounds):
        for f in data:
            t0 = time.perf_counter()
            result = costmap.update(f.rgb, f.depth, f.radar, f.world_from_base)
            totals.append((time.perf_counter() - t0) * 1e3)
            seg.append(result.timings_ms["segment"])
    return float(np.median(totals)), float(np.median(seg))


def model_markdown(result: dict, command: str) -> str:
    h, w = result["default_input"]
    onnx = f"{result['default_onnx_ms']:.1f} ms ({1e3 / result['default_onnx_ms']:.1f} fps)" \
        if result.get("default_onnx_ms") else "not measured (onnxruntime missing)"
    lines = ["## Segmentation network and the whole update", "", f"Command: `{command}`  ",
             f"Machine: {machine()}  ", f"Date: {datetime.date.today().isoformat()}", "",
             f"Batch 1, inference mode, {result['threads']} threads; medians. Weights: "
             f"{result['default_weights']} (speed does not depend on them).", "",
             "| graph | input (H x W) | PyTorch | ONNX Runtime |", "| --- | --- | --- | --- |",
             f"| `glassformer_b0_fast` (the fast default variant) | {h} x {w} | {result['default_torch_ms']:.1f} ms "
             f"({1e3 / result['default_torch_ms']:.1f} fps) | {onnx} |",
             f"| the same weights, decoder as published | {h} x {w} | {result['default_published_ms']:.1f} ms "
             f"({1e3 / result['default_published_ms']:.1f} fps) | - |",
             f"| reference GlassFormer-B2, decoder as published | 402 x 402 | {result['reference_b2_ms']:.0f} ms "
             f"({1e3 / result['reference_b2_ms']:.1f} fps) | - |",
             f"| GlassFormer-B2, decoder collapsed (our default order) | 402 x 402 | {result['b2_collapsed_ms']:.0f} ms "
             f"({1e3 / result['b2_collapsed_ms']:.1f} fps) | - |", "",
             "The default order computes the decoder as one linear map per stage applied at the stage's own "
             "size (`GlassFormer.stage_logit_maps`): the published decoder has no activation, so this gives "
             "the same logits within float rounding (tests/test_model.py checks 1e-5).", "",
             f"Whole `GlassCostmap.update` with `glassformer_b0_fast` (PyTorch backend) on 640 x 480 frames: "
             f"**{result['update_ms']:.1f} ms ({result['update_hz']:.1f} Hz)**, of which the segmenter "
             f"{result['segment_ms']:.1f} ms. Goal 20 Hz: {'met' if result['update_hz'] >= 20 else 'NOT met'}."]
    if result.get("update_onnx_ms"):
        hz = 1e3 / result["update_onnx_ms"]
        lines += ["", f"The same with the ONNX Runtime backend (`config.model.backend = \"onnx\"`, after "
                  f"`glassnav export-onnx`): **{result['update_onnx_ms']:.1f} ms ({hz:.1f} Hz)**; goal 20 Hz: "
                  f"{'met' if hz >= 20 else 'NOT met'}."]
    lines.append("")
    return "\n".join(lines)


def bench_render(frames: int = 10, sizes: tuple = ((320, 240), (640, 480))) -> dict:
    """Frames per second of the simulator's camera and radar on a built-in scene, per image size."""
    from glassnav.sim import camera as sim_camera
    from glassnav.sim import radar as sim_radar
    from glassnav.sim.geometry import build
    from glassnav.sim.library import builtin
    from glassnav.sim.simulate import Rig, poses

    scene = builtin("office_meeting_room")
    geometry = build(scene)
    frame_poses = poses(scene, frames)
    out = {"scene": scene.name, "frames": len(frame_poses), "sizes": {}}
    for size in sizes:
        rig = Rig.for_scene(scene, size)
        cam_s, radar_s = [], []
        for i, world_from_base in enumerate(frame_poses):
            rng = np.random.default_rng(i)
            world_from_camera = world_from_base @ rig.base_from_camera
            t0 = time.perf_counter()
            sim_camera.render(geometry, rig.camera, world_from_camera, scene.lighting, rng, scene.seed)
            t1 = time.perf_counter()
            sim_radar.radar_frame(geometry, world_from_camera @ rig.camera_from_radar, rig.radar, rng)
            radar_s.append(time.perf_counter() - t1)
            cam_s.append(t1 - t0)
        cam, radar = float(np.median(cam_s)), float(np.median(radar_s))
        out["sizes"][f"{size[0]}x{size[1]}"] = {"camera_ms": cam * 1e3, "radar_ms": radar * 1e3,
                                                "fps": 1.0 / (cam + radar)}
    return out


def depth_cloud_world(depth: np.ndarray, config: GlassnavConfig, world_from_base: np.ndarray,
                      stride: int = 1) -> tuple:
    """Every ``stride``-th valid depth pixel (sensor units) as a world point cloud (N, 3), and the
    camera origin."""
    world_from_camera = world_from_base @ np.asarray(config.base_from_camera)
    depth_m = depth.astype(np.float64) * config.camera.depth_scale_m
    return (depth_points_world(depth_m, config.camera, world_from_camera, stride=stride),
            world_from_camera[:3, 3].copy())


def _bench_octomap(frames: list, config: GlassnavConfig, stride: int = 1) -> dict | None:
    try:
        import pyoctomap
    except ImportError:
        return None
    tree = pyoctomap.OcTree(config.grid.resolution_m)
    times, points = [], []
    for f in frames:
        cloud, origin = depth_cloud_world(f.depth, config, f.world_from_base, stride)
        t0 = time.perf_counter()
        tree.insertPointCloud(cloud, origin, max_range=config.grid.obstacle_max_range_m)
        times.append((time.perf_counter() - t0) * 1e3)
        points.append(len(cloud))
    return {"insert_ms": float(np.median(times)), "points": int(np.median(points)),
            "resolution_m": config.grid.resolution_m, "max_range_m": config.grid.obstacle_max_range_m,
            "stride": stride, "frames": len(frames), "version": getattr(pyoctomap, "__version__", "?")}


def bench_tracking(frames: int = 12, repeats: int = 10, size: tuple[int, int] = (320, 240)) -> dict:
    """The pane tracker's and the voxel map's cost per frame, and the glass recall of every built-in
    scene replayed with and without the tracker (radar prior segmenter)."""
    from glassnav.metrics import false_obstacle_share, glass_recall
    from glassnav.sim.library import builtin, builtin_names
    from glassnav.sim.simulate import poses

    out: dict = {"frames": frames, "size": f"{size[0]}x{size[1]}", "scenes": {}}
    with tempfile.TemporaryDirectory() as tmp:
        session = Session.open(simulate_session(bench_scene(frames), Path(tmp) / "bench"))
        data = [session[i] for i in range(len(session))]
        config = session.apply_to(GlassnavConfig(model=ModelConfig(path="none")))
        # Tracker on the 640 x 480 frames; the 3D map beside a 2D grid at the same 0.10 m.
        laps = _stage_medians(GlassCostmap(dataclasses.replace(config, tracking=True)), data, repeats)
        out["tracking_ms"] = laps["tracking"]
        coarse = dataclasses.replace(config, maps="both", grid=dataclasses.replace(config.grid, resolution_m=0.10))
        laps = _stage_medians(GlassCostmap(coarse), data, repeats)
        out["grid_010_ms"], out["scan_ms"], out["voxels_010_ms"] = laps["grid"], laps["scan"], laps["voxels"]
        out["voxel_stride"] = coarse.voxel.stride_for(coarse.camera.fx)
        for name in builtin_names():
            scene = builtin(name)
            folder = simulate_session(scene, Path(tmp) / name, size=size)
            truth = _load_truth(folder)
            row = {"frames": len(poses(scene))}
            for label, tracking in (("prior", False), ("prior_tracker", True)):
                s = Session.open(folder)
                costmap = GlassCostmap(s.apply_to(GlassnavConfig(tracking=tracking, model=ModelConfig(path="none"))))
                for i in range(len(s)):
                    f = s[i]
                    costmap.update(f.rgb, f.depth, f.radar, f.world_from_base)
                grid = costmap.grid_map()
                row[label] = {"glass_recall": glass_recall(truth, grid)[0],
                              "false_obstacles": false_obstacle_share(truth, grid)}
            out["scenes"][name] = row
    return out


def _stage_medians(costmap: GlassCostmap, data: list, repeats: int) -> dict[str, float]:
    laps: dict[str, list[float]] = {}
    for _ in range(repeats):
        for f in data:
            for stage, ms in costmap.update(f.rgb, f.depth, f.radar, f.world_from_base).timings_ms.items():
                laps.setdefault(stage, []).append(ms)
    return {k: float(np.median(v)) for k, v in laps.items()}


def _load_truth(session_folder: Path):
    from glassnav.exports import load_map

    return load_map(session_folder / "gt" / "map.npz")


def tracking_markdown(result: dict, command: str) -> str:
    ratio = result["voxels_010_ms"] / (result["scan_ms"] + result["grid_010_ms"])
    verdict = "met" if ratio <= 2.0 else "NOT met"
    lines = ["## Pane tracker and 3D voxel map", "", f"Command: `{command}`  ", f"Machine: {machine()}  ",
             f"Date: {datetime.date.today().isoformat()}", "",
             f"Per-frame cost on the core benchmark's {result['frames']} frames (640 x 480), medians, in a run "
             f"of its own (so not the core table's figures):", "",
             "| step | ms | goal |", "| --- | --- | --- |",
             f"| pane tracker (`tracking` stage: plane fits, association, filters, pane rasterisation) | "
             f"{result['tracking_ms']:.2f} | 2 ms: {'met' if result['tracking_ms'] <= 2.0 else 'NOT met'} |",
             f"| 2D grid update at 0.10 m (`grid`) | {result['grid_010_ms']:.2f} | |",
             f"| 3D voxel map update at 0.10 m (`voxels`, every {result['voxel_stride']}th depth pixel) | "
             f"{result['voxels_010_ms']:.2f} | comparable to the 2D grid: {verdict} |", "",
             f"The 2D grid's depth-to-scan step (`scan`, {result['scan_ms']:.2f} ms) comes on top of its update; "
             f"the voxel update ray-casts the depth points themselves. Voxel map against scan + grid: "
             f"{ratio:.1f}x (counted as comparable up to 2x).", "",
             f"Glass recall (share of ground-truth glass cells marked occupied, one-cell tolerance) and false "
             f"obstacles (occupied cells away from every ground-truth obstacle, over observed free cells) of each "
             f"built-in scene replayed at {result['size']} with the radar prior as the glass mask, without and "
             f"with the tracker. These count every ground-truth cell (`glassnav.metrics`); the map-quality "
             f"section counts only the cells the camera could observe (`glassnav.evaluation.map_metrics`), so "
             f"its figures differ:", "",
             "| scene | frames | recall, no tracker | recall, tracker | false obstacles, no tracker | "
             "false obstacles, tracker |", "| --- | --- | --- | --- | --- | --- |"]
    for name, row in result["scenes"].items():
        a, b = row["prior"], row["prior_tracker"]
        lines.append(f"| {name} | {row['frames']} | {_share(a['glass_recall'])} | {_share(b['glass_recall'])} | "
                     f"{_share(a['false_obstacles'])} | {_share(b['false_obstacles'])} |")
    return "\n".join(lines + [""])


def _share(x: float) -> str:
    return "-" if x != x else f"{x:.1%}"  # NaN: nothing to count (a scene without glass)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def markdown(result: dict, command: str) -> str:
    today = datetime.date.today().isoformat()
    lines = [
        "## Core update, everything but the network (640 x 480)", "",
        f"Command: `{command}`  ", f"Machine: {machine()}  ", f"Date: {today}", "",
        f"{result['updates']} updates over {result['frames']} simulated frames ({result['image']}, a glass pane "
        "2.5 m ahead, a wall behind it); medians. `segment` is the glass mask step: without a model it is "
        "the radar prior itself, so it costs nothing here.", "",
        "| stage | ms |", "| --- | --- |",
    ]
    lines += [f"| {s} | {ms:.2f} |" for s, ms in result["stage_ms"].items()]
    lines += [f"| **whole update** | **{result['update_ms']:.2f}** (p95 {result['update_p95_ms']:.2f}) |", ""]
    oc = result.get("octomap")
    if oc:
        st = result["octomap_strided"]
        lines += [f"OctoMap `insertPointCloud` of the same {oc['frames']} frames (pyoctomap {oc['version']}, "
                  f"{oc['resolution_m']} m, max range {oc['max_range_m']} m, medians): each frame's whole cloud "
                  f"({oc['points']} points) **{oc['insert_ms']:.0f} ms**, {result['octomap_ratio']:.0f}x the "
                  f"glassnav update; the pixels glassnav's scan reads (one in {st['stride']} along each image axis, "
                  f"{st['points']} points) {st['insert_ms']:.0f} ms, {result['octomap_strided_ratio']:.0f}x.", ""]
        ok_ms, ok_ratio = result["update_ms"] <= 10.0, result["octomap_ratio"] >= 50.0
        ok_strided = result["octomap_strided_ratio"] >= 50.0
        lines += [f"Goals: whole update 10 ms or less ({'met' if ok_ms else 'NOT met'}), at least 50x cheaper "
                  f"than OctoMap's insert of the frame ({'met' if ok_ratio else 'NOT met'}; given only the "
                  f"pixels glassnav reads, {'met' if ok_strided else 'NOT met'}).", ""]
    else:
        lines += ["OctoMap not measured: pyoctomap is not installed (`pip install 'glassnav[bench]'`).", ""]
    return "\n".join(lines)


def render_markdown(result: dict, command: str) -> str:
    lines = ["## Simulator rendering speed", "", f"Command: `{command}`  ", f"Machine: {machine()}  ",
             f"Date: {datetime.date.today().isoformat()}", "",
             f"Scene `{result['scene']}`, {result['frames']} poses along its trajectory; medians per frame.", "",
             "| image | camera (RGB, depth, mask) ms | radar ms | frames/s | goal |", "| --- | --- | --- | --- | --- |"]
    goals = {"320x240": 10.0, "640x480": 3.0}
    for size, r in result["sizes"].items():
        goal = goals.get(size)
        verdict = f"{goal:.0f} fps: {'met' if r['fps'] >= goal else 'NOT met'}" if goal else ""
        lines.append(f"| {size} | {r['camera_ms']:.0f} | {r['radar_ms']:.1f} | {r['fps']:.1f} | {verdict} |")
    return "\n".join(lines + [""])


def run(out: str | None, frames: int, repeats: int, what: str = "all", scenes: list[str] | None = None,
        max_frames: int | None = None) -> str:
    command = (f"glassnav bench --frames {frames} --repeats {repeats}" + (f" --only {what}" if what != "all" else "")
               + (f" --scenes {','.join(scenes)}" if scenes else "") + (f" --max-frames {max_frames}" if max_frames else "")
               + (f" --out {out}" if out else ""))
    texts = []
    if what in ("all", "maps"):
        from glassnav.evaluation_report import bench_maps, maps_markdown

        figures = Path(out).parent / "figures" if out else None
        texts.append(maps_markdown(bench_maps(scenes=scenes, max_frames=max_frames, figures_dir=figures), command,
                                   machine()))
    if what in ("all", "core"):
        texts.append(markdown(bench_core(frames=frames, repeats=repeats), command))
    if what in ("all", "model"):
        texts.append(model_markdown(bench_model(frames=frames, repeats=repeats), command))
    if what in ("all", "scale"):
        from glassnav.scale import bench_scale, scale_markdown

        texts.append(scale_markdown(bench_scale(), command, machine(), datetime.date.today().isoformat()))
    if what in ("all", "tracking"):
        texts.append(tracking_markdown(bench_tracking(frames=frames, repeats=repeats), command))
    if what in ("all", "render"):
        texts.append(render_markdown(bench_render(frames=frames), command))
    if out:
        for text in texts:
            _write_section(Path(out), text)
    return "\n".join(texts)


def _write_section(path: Path, section: str) -> None:
    """Replace (or append) the core-update section of a Markdown file, keeping the rest."""
    title = section.splitlines()[0]
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    if title in old:
        head, rest = old.split(title, 1)
        nxt = rest.find("\n## ")
        tail = rest[nxt + 1:] if nxt >= 0 else ""
        new = head + section + ("\n" + tail if tail else "")
    else:
        new = old.rstrip() + "\n\n" + section
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(new.rstrip() + "\n")
    os.replace(tmp, path)


