"""Map metrics on hand-made grids with known answers."""

import dataclasses
import math

import numpy as np
import pytest

from glassnav.config import CameraConfig, GlassnavConfig, GridConfig, ModelConfig
from glassnav.evaluation import evaluate_map, map_metrics, project_voxels, visible_cells
from glassnav.exports import save_npz
from glassnav.geometry import from_xy_yaw
from glassnav.gridmap import GridMap

G = GridConfig()
RES = 0.1


def grid(occupied=(), glass=(), free=None, shape=(20, 20), origin=(0.0, 0.0)) -> GridMap:
    """A map with ``occupied`` / ``glass`` (row, col) cells, every other cell free (or unknown outside
    ``free``, a bool mask)."""
    log_odds = np.full(shape, G.clamp_min, np.float32)
    observed = np.ones(shape, bool) if free is None else free.copy()
    g = np.zeros(shape, np.float32)
    for r, c in occupied:
        log_odds[r, c], observed[r, c] = G.clamp_max, True
    for r, c in glass:
        log_odds[r, c], g[r, c], observed[r, c] = G.clamp_max, G.glass_clamp_max, True
    log_odds[~observed] = 0.0
    return GridMap(log_odds=log_odds, glass=g, observed=observed, origin_xy_m=origin, resolution_m=RES,
                   occupied_logodds=G.occupied_logodds, free_logodds=G.free_logodds, glass_threshold=G.glass_threshold)


# Truth: an opaque wall along column 15 (rows 0..19) and a pane along row 5, columns 2..11 (10 cells).
WALL = [(r, 15) for r in range(20)]
PANE = [(5, c) for c in range(2, 12)]
TRUTH = grid(occupied=WALL, glass=PANE)
ALL = np.ones((20, 20), bool)


def test_perfect_map_scores_one():
    m = map_metrics(TRUTH, TRUTH, ALL)
    assert m["glass_recall"] == 1.0 and m["opaque_recall"] == 1.0 and m["iou"] == 1.0
    assert m["false_obstacles"] == 0.0 and m["unknown"] == 0.0
    assert m["glass_cells"] == 10 and m["opaque_cells"] == 20 and m["observable_cells"] == 400


def test_depth_only_map_misses_the_pane():
    m = map_metrics(TRUTH, grid(occupied=WALL), ALL)
    assert m["glass_recall"] == 0.0 and m["opaque_recall"] == 1.0
    assert m["iou"] == pytest.approx(20 / 30)  # 20 matched, 10 missed, none false


def test_one_cell_offset_is_tolerated_two_are_not():
    shifted = grid(occupied=WALL, glass=[(6, c) for c in range(2, 12)])
    assert map_metrics(TRUTH, shifted, ALL)["glass_recall"] == 1.0
    far = grid(occupied=WALL, glass=[(7, c) for c in range(2, 12)])
    m = map_metrics(TRUTH, far, ALL)
    assert m["glass_recall"] == 0.0
    # The pane two cells off is ten false obstacles among the free cells away from every obstacle.
    free_far = 400 - 30 - len({(r + dr, c + dc) for r, c in WALL + PANE for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                              if 0 <= r + dr < 20 and 0 <= c + dc < 20} - set(WALL + PANE))
    assert m["false_obstacles"] == pytest.approx(10 / free_far)
    assert m["iou"] == pytest.approx(20 / (20 + 10 + 10))


def test_half_the_pane_and_unknown_cells():
    free = np.zeros((20, 20), bool)
    free[:, :10] = True  # the map saw the left half only
    m = map_metrics(TRUTH, grid(occupied=[], glass=[(5, c) for c in range(2, 7)], free=free), ALL)
    assert m["glass_recall"] == pytest.approx(0.6)  # columns 2..7 (7 within one cell of 6) of 2..11
    assert m["opaque_recall"] == 0.0
    assert m["unknown"] == pytest.approx(200 / 400)


def test_only_observable_cells_count():
    visible = np.zeros((20, 20), bool)
    visible[:, :8] = True  # the pane's columns 2..7 only; the wall never observable
    m = map_metrics(TRUTH, grid(occupied=WALL, glass=[(5, c) for c in range(2, 5)]), visible)
    assert m["glass_cells"] == 6 and m["opaque_cells"] == 0
    assert m["glass_recall"] == pytest.approx(4 / 6)  # columns 2..5
    assert math.isnan(m["opaque_recall"])


def test_a_map_on_another_origin_is_compared_in_world_coordinates():
    offset = grid(occupied=[(r + 3, 15 + 2) for r, _ in WALL[:17]], glass=[(8, c + 2) for c in range(2, 12)],
                  shape=(25, 25), origin=(-0.2, -0.3))
    m = map_metrics(TRUTH, offset, ALL)
    # Wall rows 0..16 are mapped; row 17 is within one cell of row 16, rows 18 and 19 are not.
    assert m["glass_recall"] == 1.0 and m["opaque_recall"] == pytest.approx(18 / 20)


def test_visibility_stops_at_the_first_obstacle():
    truth = grid(occupied=[(r, 10) for r in range(20)])  # a wall at x = 1.0..1.1 m
    cam = CameraConfig().scaled_to(64, 48)
    camera_pose = from_xy_yaw(0.25, 1.0, 0.0) @ np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0.5], [0, 0, 0, 1.0]])
    visible = visible_cells(truth, [camera_pose], cam, max_range_m=5.0)
    assert visible[10, 10] and visible[10, 5]  # the wall cell itself and the space before it
    assert not visible[10, 11:].any()  # nothing behind the wall
    assert not visible[10, 0]  # behind the camera
    half = math.atan(cam.width / (2 * cam.fx))
    # At x = 0.75 m (0.5 m ahead) the field of view is 2 * 0.5 * tan(half) wide.
    seen_rows = np.flatnonzero(visible[:, 7])
    width_m = (seen_rows.max() - seen_rows.min() + 1) * RES
    assert width_m == pytest.approx(2 * 0.5 * math.tan(half), abs=2 * RES)


def test_project_voxels_band_and_occupied_wins():
    g = GridConfig(resolution_m=0.1)
    undecided = 0.5 * (g.occupied_logodds + g.free_logodds)
    centres = np.array([[0.05, 0.05, 0.025], [0.05, 0.05, 0.9], [0.35, 0.05, 2.5],  # floor, in band, above
                        [0.05, 0.05, 0.5], [0.15, 0.05, 0.5], [0.15, 0.05, 1.2], [0.25, 0.05, 1.0]])
    log_odds = np.array([g.clamp_max, g.clamp_max, g.clamp_max, g.clamp_min, g.clamp_min, undecided,
                         undecided])  # (0.15, 0.05): free and undecided voxels; (0.25, 0.05): one undecided
    m = project_voxels(centres, log_odds, g)
    cell = {name: m.cell_of(np.array([xy]))[0] for name, xy in
            (("both", (0.05, 0.05)), ("free", (0.15, 0.05)), ("undecided", (0.25, 0.05)), ("above", (0.35, 0.05)))}
    occupancy = m.occupancy()
    assert occupancy[tuple(cell["both"])] == 100 and occupancy[tuple(cell["free"])] == 0
    # One voxel in the column neither occupied nor free by the grid's thresholds: unknown, as glassnav's
    # own grid leaves such a cell (OctoMap's 0.5 threshold would have called it one or the other).
    assert occupancy[tuple(cell["undecided"])] == -1 and m.observed[tuple(cell["undecided"])]
    r, c = cell["above"]
    inside = 0 <= r < occupancy.shape[0] and 0 <= c < occupancy.shape[1]
    assert not inside or occupancy[r, c] == -1  # above the band: no obstacle for the robot


def test_octomap_voxels_are_voxel_centres_pruned_leaves_included():
    pyoctomap = pytest.importorskip("pyoctomap")
    from glassnav.evaluation import octomap_voxels

    tree = pyoctomap.OcTree(0.05)
    # A wall of points 2 m off: the rays clear a wide free volume, which the tree prunes into big leaves.
    ys, zs = np.meshgrid(np.arange(-0.5, 0.5, 0.01), np.arange(0.0, 1.0, 0.01))
    wall = np.column_stack([np.full(ys.size, 2.01), ys.ravel(), zs.ravel()])
    tree.insertPointCloud(wall, np.array([0.01, 0.01, 0.51]), max_range=5.0)
    sizes = [leaf.getSize() for leaf in tree.begin_leafs()]
    assert max(sizes) > 0.05  # pruned leaves present
    centres, log_odds = octomap_voxels(tree)
    assert len(centres) == sum(round(size / 0.05) ** 3 for size in sizes)  # every voxel of every leaf
    big = next(leaf for leaf in tree.begin_leafs() if leaf.getSize() > 0.05)
    corner = np.asarray(big.getCoordinate()) - big.getSize() / 2 + 0.025  # a voxel inside a pruned leaf
    assert np.isclose(centres, corner, atol=1e-4).all(axis=1).any()
    # Every voxel sits at a voxel centre (k + 1/2) * res, and the tree's own key lookup agrees.
    frac = centres / 0.05 - 0.5
    assert np.allclose(frac, np.round(frac), atol=1e-4)
    for i in np.linspace(0, len(centres) - 1, 50).astype(int):
        key_centre = np.asarray(tree.keyToCoord(tree.coordToKey(centres[i])))
        assert np.allclose(centres[i], key_centre, atol=1e-4)
        assert log_odds[i] == pytest.approx(tree.search(centres[i]).getLogOdds(), abs=1e-6)
    assert len(np.unique(np.floor(centres / 0.05).astype(int), axis=0)) == len(centres)  # no voxel twice
    assert (log_odds > 0).sum() >= 20 * 20 - 40  # the wall's 1 m x 1 m of 5 cm voxels, occupied


def test_evaluate_map_reads_a_replay_result(tmp_path):
    from glassnav.sim.ground_truth import ground_truth_map
    from glassnav.sim.library import builtin

    truth = ground_truth_map(builtin("pane_room"))
    save_npz(truth, tmp_path / "map.npz")
    m = evaluate_map(tmp_path, "pane_room")
    assert m["glass_recall"] == 1.0 and m["opaque_recall"] == 1.0 and m["false_obstacles"] == 0.0
    assert m["glass_cells"] > 0


def test_evaluate_map_takes_the_folder_its_npz_or_its_nav2_yaml(tmp_path):
    """All three name the same replay: the poses come from its session, and the trinary nav2 map
    scores as the lossless grid does."""
    from glassnav.replay import replay
    from glassnav.sim.library import builtin
    from glassnav.sim.simulate import simulate_session

    session = simulate_session(builtin("pane_room"), tmp_path / "s", size=(160, 120), max_frames=12)
    replay(session, tmp_path / "out", config=GlassnavConfig(model=ModelConfig(path="none")), progress=False)
    runs = [evaluate_map(p, "pane_room") for p in (tmp_path / "out", tmp_path / "out" / "map.npz",
                                                   tmp_path / "out" / "map.yaml")]
    assert {r["poses_from"] for r in runs} == {f"session {session}"}
    for key in ("glass_recall", "opaque_recall", "false_obstacles", "glass_cells"):
        assert runs[2][key] == pytest.approx(runs[0][key], abs=0.02) and runs[1][key] == runs[0][key], key
    assert runs[0]["glass_recall"] > 0.5


def test_evaluate_map_scores_with_the_grid_config_the_map_was_built_with(tmp_path):
    """A replay with a shorter obstacle range observes fewer cells; scored with the default range, the
    cells it could not see would count against it."""
    import dataclasses
    import json

    from glassnav.replay import replay
    from glassnav.sim.library import builtin
    from glassnav.sim.simulate import simulate_session

    session = simulate_session(builtin("pane_room"), tmp_path / "s", size=(160, 120), max_frames=6)
    base = GlassnavConfig(model=ModelConfig(path="none"))
    short = dataclasses.replace(base, grid=dataclasses.replace(base.grid, obstacle_max_range_m=2.0))
    replay(session, tmp_path / "out", config=short, progress=False)
    by_dir, by_yaml = evaluate_map(tmp_path / "out", "pane_room"), evaluate_map(tmp_path / "out" / "map.yaml", "pane_room")
    assert by_dir["grid_config_from"] == str(tmp_path / "out" / "map.npz")
    assert by_yaml["grid_config_from"] == str(tmp_path / "out" / "config.json")
    assert by_yaml["observable_cells"] == by_dir["observable_cells"]
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "map.npz").write_bytes((tmp_path / "out" / "map.npz").read_bytes())
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    from glassnav.exports import load_map
    save_npz(load_map(bare / "map.npz"), bare / "map.npz")  # the same cells, no config stored
    default = evaluate_map(bare, "pane_room")
    assert default["grid_config_from"] == "defaults" and config["grid"]["obstacle_max_range_m"] == 2.0
    assert by_dir["observable_cells"] < default["observable_cells"]
    (bare / "config.json").write_text(json.dumps({"model_type": "segformer"}))  # someone else's config
    other = evaluate_map(bare, "pane_room")
    assert other["grid_config_from"].startswith("defaults (") and "config.json" in other["grid_config_from"]
    assert other["observable_cells"] == default["observable_cells"]
    from glassnav.errors import InputError

    np_arrays = dict(np.load(tmp_path / "out" / "map.npz"))
    np.savez(bare / "map.npz", **{**np_arrays, "config_json": np.array(json.dumps({"grid": {"bogus": 1}}))})
    with pytest.raises(InputError, match="map.npz: the stored config is not a glassnav config"):
        evaluate_map(bare, "pane_room")


def test_false_obstacles_count_occupied_cells_away_from_every_real_one():
    from glassnav.metrics import false_obstacle_share

    assert false_obstacle_share(TRUTH, TRUTH) == 0.0
    # free in the truth, away from the wall and the pane: 20 x 20 minus the dilated obstacles
    near = grid(occupied=WALL + [(r, c) for r in range(20) for c in (14, 16)]
                + [(r, c) for r in (4, 5, 6) for c in range(1, 13)])
    free_far = int((near.occupancy() == 0).sum())
    blobs = [(12, 3), (12, 4), (18, 8)]  # three false cells in open space
    beside = [(r, 14) for r in range(20)]  # the wall drawn a cell to the side: within the tolerance
    assert false_obstacle_share(TRUTH, grid(occupied=WALL + blobs + beside, glass=PANE)) == pytest.approx(3 / free_far)
    assert false_obstacle_share(TRUTH, grid(occupied=WALL + beside, glass=PANE), tolerance_cells=0) == pytest.approx(
        20 / int((TRUTH.occupancy() == 0).sum()))
    seen = np.zeros((20, 20), bool)
    seen[10:20, 0:10] = True  # only the cells the map observed count: 100, all free and far in the truth
    assert false_obstacle_share(TRUTH, grid(occupied=blobs, free=seen)) == pytest.approx(3 / 100)


def test_a_gap_is_only_a_glass_cell_the_map_calls_free_not_an_unknown_one():
    from glassnav.metrics import glass_free_share

    unknown_pane = np.ones((20, 20), bool)
    unknown_pane[5, 2:12] = False  # never observed: unknown, which a planner does not drive through as free
    assert glass_free_share(TRUTH, grid(occupied=WALL, free=unknown_pane)) == 0.0
    assert glass_free_share(TRUTH, grid(occupied=WALL)) == 1.0


def test_a_pane_held_beside_its_cells_leaves_no_gap_with_a_tolerance():
    from glassnav.metrics import glass_free_share

    shifted = grid(occupied=WALL, glass=[(6, c) for c in range(2, 12)])
    assert glass_free_share(TRUTH, shifted) == 1.0  # every cell of the pane itself is free ...
    assert glass_free_share(TRUTH, shifted, tolerance_cells=1) == 0.0  # ... with the pane held beside it
    holed = grid(occupied=WALL, glass=[(6, c) for c in range(2, 12) if c not in (5, 6, 7)])
    assert glass_free_share(TRUTH, holed, tolerance_cells=1) == pytest.approx(1 / 10)  # column 6: no neighbour


def test_map_benchmark_takes_a_generated_scene_by_name():
    from glassnav.evaluation_report import bench_maps

    result = bench_maps(size=(160, 120), lightings=("daylight",), scenes=["generated_3"], max_frames=4, threads=1)
    rows = {r["method"]: r for r in result["rows"]}
    assert {r["scene"] for r in result["rows"]} == {"generated_3"}
    assert {"depth_only", "prior", "model"} <= set(rows)
    assert all(0.0 <= r["glass_recall"] <= 1.0 for r in rows.values() if r["glass_recall"] == r["glass_recall"])
    from glassnav.evaluation_report import maps_markdown

    text = maps_markdown(result, "glassnav bench --only maps --scenes generated_3", "test machine")
    assert "Each of the scenes `generated_3`, rendered at 160x120 along its trajectory (4 frames spread along it)" in text
    assert "Every built-in scene" not in text


def test_goals_on_scenes_without_glass_are_not_applicable():
    import warnings

    from glassnav.evaluation_report import _summary
    from glassnav.metrics import glass_recall, glass_free_share

    row = {"scene": "s", "lighting": "any", "glass_recall": float("nan"), "opaque_recall": 0.9,
           "false_obstacles": 0.01, "iou": 0.8, "unknown": 0.1}
    rows = [dict(row, method="depth_only"), dict(row, method="model_tracker", lighting="daylight")]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the mean of no glass recall
        text = "\n".join(_summary(rows))
    assert "glass recall 95 % or more (n/a)" in text and "depth-only grid (met)" in text
    from glassnav.sim.ground_truth import ground_truth_map
    from glassnav.sim.scene import parse_scene

    no_glass = ground_truth_map(parse_scene({"format": "glassnav-scene", "version": 1, "name": "w",
                                             "walls": [{"from": [0, 0], "to": [2, 0]}]}))
    held, seen, cells = glass_recall(no_glass, no_glass)
    assert cells == 0 and math.isnan(held) and math.isnan(seen) and math.isnan(glass_free_share(no_glass, no_glass))


@pytest.mark.parametrize("metric", ["map_metrics", "glass_recall", "glass_free_share", "false_obstacle_share"])
def test_a_map_at_another_resolution_is_refused(metric):
    from glassnav import metrics
    from glassnav.errors import InputError

    coarse = dataclasses.replace(TRUTH, resolution_m=2 * RES)
    score = (lambda t, g: map_metrics(t, g, ALL)) if metric == "map_metrics" else getattr(metrics, metric)
    with pytest.raises(InputError, match="expected the ground truth's resolution"):
        score(TRUTH, coarse)
