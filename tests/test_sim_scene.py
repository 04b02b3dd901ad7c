import json
import math

import numpy as np
import pytest

from glassnav.config import GridConfig
from glassnav.sim.ground_truth import ground_truth_map
from glassnav.sim.library import builtin, builtin_names, generate, resolve
from glassnav.sim.scene import SceneError, Trajectory, load_scene, parse_scene
from glassnav.sim.trajectory import sample

BASE = {"format": "glassnav-scene", "version": 1, "name": "t", "seed": 1}


def _scene(**fields):
    return parse_scene({**BASE, **fields})


def test_round_trip_through_json(tmp_path):
    scene = builtin("office_meeting_room")
    path = tmp_path / "s.json"
    path.write_text(json.dumps(scene.to_dict()))
    assert load_scene(path) == scene


@pytest.mark.parametrize("fields, needle", [
    ({"walls": [{"from": [0, 0], "to": [1, 0], "colour": "red"}]}, "walls[0]: unknown field(s) ['colour']"),
    ({"walls": [{"from": [0, 0], "to": [1, 0], "material": "cardboard"}]}, "walls[0].material: unknown material 'cardboard'"),
    ({"glass": [{"from": [0, 0], "to": [1, 0], "kind": "skylight"}]}, "glass[0].kind"),
    ({"glass": [{"from": [0, 0], "to": [1, 0], "bottom": 2.0, "top": 1.0}]}, "bottom < top"),
    ({"glass": [{"from": [0, 0], "to": [1, 0], "tint": [1.2, 1, 1]}]}, "glass[0].tint"),
    ({"boxes": [{"center": [0, 0], "size": [1, 0, 1]}]}, "boxes[0].size"),
    ({"lighting": "moonlight"}, "lighting"),
    ({"trajectory": {"waypoints": [[0, 0, 0]]}}, "at least two"),
    ({"camera": {"widht": 640}}, "camera: unknown field(s) ['widht']"),
    ({"base_from_camera": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "base_from_camera"),
    ({"floor": "wood"}, "unknown field(s) ['floor']"),
    ({"seed": -1}, "seed: expected an integer >= 0"),
    ({"radar": {"hwaas": 0}}, "radar.hwaas must be 1..511"),
    ({"radar": {"num_points": 2.5}}, "radar.num_points must be an integer"),
    ({"camera": {"width": 160.5}}, "camera.width must be an integer"),
    ({"trajectory": {"waypoints": [[0, 0, 0], [5, 0, 0]], "speed_m_s": 1e-9}}, "expected at most 1000000"),
    ({"version": 2}, "version"),
    ({"walls": [{"from": [0, 0], "to": [1, 0], "height": 4.0}]}, "ceiling_m"),
    # An in-place half turn takes 4 s at 45 deg/s: 4e6 frames at 1 MHz although the robot never moves.
    ({"trajectory": {"waypoints": [[0, 0, 0], [0, 0, 180]], "rate_hz": 1e6}}, "4e+06 frames"),
    # The name names the dataset's files: no folders, no escaping the split folder.
    ({"name": "../../escaped"}, "name: '../../escaped'"),
    ({"name": "sub/dir"}, "name: 'sub/dir'"),
    ({"name": ".hidden"}, "name: '.hidden'"),
    ({"name": ""}, "name: ''"),
    # Sensor sections hold what a real sensor can do, in finite numbers.
    ({"radar": {"beamwidth_deg": 400.0}}, "radar.beamwidth_deg must be below 180"),
    ({"radar": {"base_step_length_m": float("inf")}}, "radar.base_step_length_m must be a finite number"),
    ({"radar": {"num_points": 4_000_000_000}}, "must be at most 65535"),
    ({"radar": {"step_length": 100000}}, "where ranges alias"),
    ({"radar": {"start_point": -100000}}, "where ranges alias"),
    ({"camera": {"cx": float("nan")}}, "camera.cx must be a finite number"),
    ({"camera": {"fx": float("inf")}}, "camera.fx must be a finite number"),
    ({"camera": {"width": 1_000_000, "height": 1_000_000}}, "must be at most 8192"),
])
def test_bad_scene_names_the_field(fields, needle):
    with pytest.raises(SceneError) as info:
        _scene(**fields)
    assert needle in str(info.value)


def test_bad_json_names_file_and_line(tmp_path):
    path = tmp_path / "s.json"
    path.write_text('{\n "format": "glassnav-scene",\n "version": 1,,\n}')
    with pytest.raises(SceneError, match=r"s.json, line 3"):
        load_scene(path)


def test_trajectory_runs_at_the_given_speed_and_rate():
    poses = sample(Trajectory(((0.0, 0.0, 0.0), (2.0, 0.0, 0.0)), speed_m_s=0.5, rate_hz=10.0))
    assert len(poses) == 41  # 4 s at 10 Hz, both ends included
    assert np.diff(poses[:, 0]) == pytest.approx(0.05)
    turn = sample(Trajectory(((0.0, 0.0, 0.0), (0.0, 0.0, 90.0)), speed_m_s=0.5, rate_hz=4.0))
    assert len(turn) == 9  # 90 degrees at 45 deg/s: 2 s
    assert turn[-1, 2] == pytest.approx(math.pi / 2)


def test_names_of_every_shipped_scene_pass():
    for name in builtin_names():
        assert _scene(name=name).name == name
    assert _scene(name="generated_200145").name == "generated_200145"
    assert _scene(name="my-office.v2").name == "my-office.v2"


def test_trajectory_durations_count_turns_in_place():
    t = Trajectory(((0.0, 0.0, 0.0), (0.0, 0.0, 180.0), (1.0, 0.0, 180.0)), speed_m_s=0.5, rate_hz=10.0)
    assert t.segment_durations_s() == pytest.approx([4.0, 2.0])
    assert len(sample(t)) == 61  # 6 s at 10 Hz, both ends


def test_yaw_turns_the_short_way_round():
    poses = sample(Trajectory(((0.0, 0.0, 170.0), (0.0, 0.0, -170.0)), 0.5, 10.0))
    assert np.degrees(np.abs(poses[:, 2])).min() >= 170.0 - 1e-6


def test_ground_truth_rasterises_every_wall_and_pane():
    scene = _scene(walls=[{"from": [0, 0], "to": [4, 0]}, {"from": [0, 0], "to": [3, 3]}],
                   glass=[{"from": [1, 2], "to": [1, 3.5], "kind": "door"},
                          {"from": [2, 2], "to": [3, 2], "kind": "window", "bottom": 0.8, "top": 2.0}],
                   boxes=[{"center": [3, 1], "size": [0.5, 0.3, 0.8]}])
    res = 0.05
    gt = ground_truth_map(scene, GridConfig(resolution_m=res))
    occupied, glass = gt.occupied_mask(), gt.glass_mask()
    for seg, layer in ((((0, 0), (4, 0)), occupied), (((0, 0), (3, 3)), occupied), (((1, 2), (1, 3.5)), occupied),
                       (((1, 2.06), (1, 3.44)), glass), (((2, 2), (3, 2)), occupied)):
        s = np.linspace(0, 1, 400)[:, None]
        pts = np.array(seg[0]) + s * (np.array(seg[1]) - np.array(seg[0]))
        rc = gt.cell_of(pts)
        assert layer[rc[:, 0], rc[:, 1]].all()  # every cell the segment crosses
    # The door's 5 cm frame posts and the window over its 0.8 m sill are opaque obstacles, not glass:
    # depth sees them in the height band.
    ends = gt.cell_of(np.array([[1.0, 2.01], [1.0, 3.49]]))
    window = gt.cell_of(np.array([[2.0, 2.0], [2.5, 2.0], [3.0, 2.0]]))
    assert not glass[ends[:, 0], ends[:, 1]].any() and not glass[window[:, 0], window[:, 1]].any()
    # The box's footprint is filled; a cell in the open is free.
    rc = gt.cell_of(np.array([[3.0, 1.0], [3.2, 1.1], [2.0, 1.0]]))
    assert occupied[rc[0, 0], rc[0, 1]] and occupied[rc[1, 0], rc[1, 1]]
    assert gt.occupancy()[rc[2, 0], rc[2, 1]] == 0
    # A 4 m wall at 5 cm is 80 or 81 cells, not a smear.
    row = gt.cell_of(np.array([[2.0, 0.0]]))[0, 0]
    assert 80 <= occupied[row].sum() <= 82


@pytest.mark.parametrize("extra, glass_cells_at", [
    ({"boxes": [{"center": [1.1, 2.75], "size": [0.3, 0.3, 0.8]}]}, "box"),  # a box pushed against the glass wall
    ({"walls": [{"from": [1, 2], "to": [1, 3.5]}]}, "wall"),  # the pane drawn over a wall (a mirror hung on one)
    ({"frame": 0.05, "top": 1.2}, "top bar"),  # a low pane: its top bar is in the band
    ({"kind": "window", "top": 1.2}, "lintel"),  # a frameless low window: the wall above it is in the band
    ({"top": 1.2}, "none"),  # a frameless low glass wall: no bar of any height, glass all along
    ({}, "none"),
])
def test_a_glass_cell_is_one_where_the_pane_is_the_only_obstacle(extra, glass_cells_at):
    pane = {"from": [1, 2], "to": [1, 3.5], "kind": extra.get("kind", "wall"), "frame_m": extra.get("frame", 0.0),
            "top": extra.get("top", 2.2)}
    scene = _scene(glass=[pane], walls=extra.get("walls", []), boxes=extra.get("boxes", []))
    gt = ground_truth_map(scene, GridConfig(resolution_m=0.05))
    rc = gt.cell_of(np.array([[1.0, y] for y in np.linspace(2.01, 3.49, 60)]))
    glass, occupied = gt.glass_mask()[rc[:, 0], rc[:, 1]], gt.occupied_mask()[rc[:, 0], rc[:, 1]]
    assert occupied.all()
    if glass_cells_at == "none":
        assert glass.all()  # a frameless glass wall on its own: glass along its length
    elif glass_cells_at == "box":
        assert 0 < glass.sum() < len(glass) and not glass[np.abs(np.linspace(2.01, 3.49, 60) - 2.75) < 0.1].any()
    else:
        assert not glass.any()  # depth sees the wall, or the bar, in every cell


@pytest.mark.parametrize("yaw_deg", [30, 45, 82, 97, 106])
def test_a_rotated_glass_room_is_sealed_in_the_ground_truth(yaw_deg):
    """A square room of glass walls turned by yaw_deg: no 8-connected path from inside to out (point
    sampling along each pane left cells it clips at a corner, and such rooms leaked)."""
    c, s_ = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    corners = [(3 + 1.5 * (c * x - s_ * y), 3 + 1.5 * (s_ * x + c * y)) for x, y in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    panes = [{"from": list(a), "to": list(b), "kind": "wall"} for a, b in zip(corners, corners[1:] + corners[:1])]
    gt = ground_truth_map(_scene(glass=panes), GridConfig(resolution_m=0.05))
    wall = gt.occupied_mask()
    assert gt.glass_mask().sum() > 0.8 * wall.sum()  # glass but for the frames' corner posts
    seen = np.zeros_like(wall)
    (r0, c0), = gt.cell_of(np.array([[3.0, 3.0]]))
    todo = [(r0, c0)]
    while todo:  # flood the free cells 8-connected from the room's centre
        r, col = todo.pop()
        if not (0 <= r < wall.shape[0] and 0 <= col < wall.shape[1]) or seen[r, col] or wall[r, col]:
            continue
        seen[r, col] = True
        todo += [(r + dr, col + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    assert seen.any() and not (seen[0].any() or seen[-1].any() or seen[:, 0].any() or seen[:, -1].any())


def test_builtin_library():
    names = builtin_names()
    assert len(names) >= 6
    for name in names:
        scene = builtin(name)
        assert scene.glass and scene.trajectory
        assert len(sample(scene.trajectory)) >= 30
    assert {builtin(n).lighting for n in names} >= {"daylight", "indoor", "dark", "glare"}
    assert any(g.kind == "mirror" for n in names for g in builtin(n).glass)
    with pytest.raises(SceneError, match="built-in scenes"):
        resolve("no_such_scene")
    assert resolve("generated_7") == generate(7)  # the names dataset manifests list


def test_generator_is_reproducible_and_varied():
    assert generate(5) == generate(5)
    scenes = [generate(s) for s in range(12)]
    assert len({s.to_dict()["walls"][0]["to"][0] for s in scenes}) == 12
    assert all(s.glass for s in scenes)
    assert len({s.lighting for s in scenes}) >= 3
    for s in scenes:
        parse_scene(s.to_dict())  # what it makes is a valid scene


def test_splits_are_by_scene():
    from glassnav.sim.dataset import assign_splits

    scenes = [generate(s) for s in range(10)]
    splits = assign_splits(scenes, seed=0)
    assert set(splits) == {s.name for s in scenes}
    assert sorted(set(splits.values())) == ["test", "train", "val"]
    assert assign_splits(scenes, seed=0) == splits
