"""nav2 map files, keepout masks, costmap images and .npz: bytes on disk and map_server's rules."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import yaml

from glassnav import exports as ex
from glassnav.config import CostmapConfig
from glassnav.costmap import costmap_to_occupancy_values
from glassnav.errors import ConfigError, InputError, MapFileError
from glassnav.gridmap import GridMap


def make_grid() -> GridMap:
    """5 rows x 4 cols. Row 0 (lowest y): occupied at col 1. Glass at (3, 2), unobserved (1, 3),
    one between-thresholds cell at (2, 0)."""
    log_odds = np.full((5, 4), -2.0, np.float32)
    log_odds[0, 1] = 2.5
    log_odds[2, 0] = 0.1
    glass = np.zeros((5, 4), np.float32)
    glass[3, 2] = 1.5
    observed = np.ones((5, 4), bool)
    observed[1, 3] = False
    log_odds[1, 3] = 0.0
    return GridMap(log_odds=log_odds, glass=glass, observed=observed, origin_xy_m=(-1.0, 2.0),
                   resolution_m=0.05, occupied_logodds=0.619, free_logodds=-1.409,
                   glass_threshold=0.5)


EXPECTED_OCCUPANCY = np.array([[0, 100, 0, 0],
                               [0, 0, 0, -1],
                               [-1, 0, 0, 0],
                               [0, 0, 100, 0],
                               [0, 0, 0, 0]], np.int8)


def parse_p5(data: bytes) -> tuple[int, int, np.ndarray]:
    """Minimal reader for the files glassnav writes (no comments): 'P5\\nW H\\n255\\n' + pixels."""
    magic, size, maxval, rest = data.split(b"\n", 3)
    assert magic == b"P5" and maxval == b"255"
    w, h = (int(v) for v in size.split())
    assert len(rest) == w * h
    return w, h, np.frombuffer(rest, np.uint8).reshape(h, w)


def write_map(tmp_path, pixels, *, mode=None, negate=0, occupied=0.65, free=0.196, header=None,
              name="hand") -> os.PathLike:
    pixels = np.asarray(pixels, np.uint8)
    h, w = pixels.shape
    head = header if header is not None else b"P5\n%d %d\n255\n" % (w, h)
    (tmp_path / f"{name}.pgm").write_bytes(head + pixels.tobytes())
    lines = [f"image: {name}.pgm", "resolution: 0.1", "origin: [1.5, -2.0, 0.25]",
             f"negate: {negate}", f"occupied_thresh: {occupied!r}", f"free_thresh: {free!r}"]
    if mode:
        lines.append(f"mode: {mode}")
    path = tmp_path / f"{name}.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


# --- nav2 maps ----------------------------------------------------------------------------------


def test_occupancy_grid_array_is_the_trinary_occupancy():
    grid = make_grid()
    values = ex.occupancy_grid_array(grid)
    assert values.dtype == np.int8 and values.flags.c_contiguous
    assert np.array_equal(values, EXPECTED_OCCUPANCY)


def test_write_nav2_map_writes_map_saver_pixels_top_row_first(tmp_path):
    yaml_path = ex.write_nav2_map(make_grid(), tmp_path / "map.yaml")
    assert yaml_path == tmp_path / "map.yaml"
    w, h, image = parse_p5((tmp_path / "map.pgm").read_bytes())
    assert (w, h) == (4, 5)
    # the occupied cell of row 0 (lowest y) is in the LAST image row
    assert image[4].tolist() == [254, 0, 254, 254]
    assert image[1].tolist() == [254, 254, 0, 254]  # glass row 3 -> image row 1
    assert image[2].tolist() == [205, 254, 254, 254]
    assert image[3].tolist() == [254, 254, 254, 205]
    assert image[0].tolist() == [254] * 4


def test_write_nav2_map_yaml_is_what_map_server_expects(tmp_path):
    ex.write_nav2_map(make_grid(), tmp_path / "lab.yaml")
    doc = yaml.safe_load((tmp_path / "lab.yaml").read_text())
    assert doc == {"image": "lab.pgm", "mode": "trinary", "resolution": 0.05,
                   "origin": [-1.0, 2.0, 0.0], "negate": 0, "occupied_thresh": 0.65,
                   "free_thresh": 0.196}


def test_nav2_map_round_trips_exactly(tmp_path):
    grid = make_grid()
    ex.write_nav2_map(grid, tmp_path / "map.yaml", image_name="floor 2.pgm")
    loaded = ex.read_nav2_map(tmp_path / "map.yaml")
    assert loaded.occupancy.dtype == np.int8
    assert np.array_equal(loaded.occupancy, EXPECTED_OCCUPANCY)
    assert loaded.origin_xy_m == (-1.0, 2.0) and loaded.resolution_m == 0.05
    assert loaded.yaw == 0.0 and loaded.mode == "trinary"
    assert loaded.image_path == tmp_path / "floor 2.pgm"


def test_origin_and_resolution_keep_full_precision(tmp_path):
    grid = make_grid()
    import dataclasses

    grid = dataclasses.replace(grid, origin_xy_m=(-12.345678901234567, 1e-7), resolution_m=0.025)
    ex.write_nav2_map(grid, tmp_path / "m.yaml")
    doc = yaml.safe_load((tmp_path / "m.yaml").read_text())
    assert doc["origin"] == [-12.345678901234567, 1e-7, 0.0]  # PyYAML reads 1.0e-07 as a float
    loaded = ex.read_nav2_map(tmp_path / "m.yaml")
    assert loaded.origin_xy_m == (-12.345678901234567, 1e-7) and loaded.resolution_m == 0.025


def test_trinary_pixels_read_as_map_server_reads_them(tmp_path):
    # occ = 1 - px/255: 89 -> 0.651 (occupied), 90 -> 0.647 (unknown)
    path = write_map(tmp_path, [[205, 206, 0, 254], [255, 90, 89, 50]])
    loaded = ex.read_nav2_map(path)
    # image row 1 becomes occupancy row 0
    assert loaded.occupancy.tolist() == [[0, -1, 100, 100], [-1, 0, 100, 0]]
    assert loaded.origin_xy_m == (1.5, -2.0) and loaded.yaw == 0.25 and loaded.resolution_m == 0.1


def test_thresholds_are_strict_as_in_map_server(tmp_path):
    # map_server: occupied only when occ > occupied_thresh, free only when occ < free_thresh
    occ_of_51 = 1.0 - 51 / 255  # exactly map_server's occ for pixel 51
    path = write_map(tmp_path, [[50, 51, 52]], occupied=occ_of_51, free=1.0 - 250 / 255)
    assert ex.read_nav2_map(path).occupancy.tolist() == [[100, -1, -1]]
    path = write_map(tmp_path, [[249, 250, 251]], occupied=0.65, free=1.0 - 250 / 255, name="f")
    assert ex.read_nav2_map(path).occupancy.tolist() == [[-1, -1, 0]]


def test_pgm_header_comments_and_small_maxval(tmp_path):
    header = b"P5\n# written by hand\n3 1 # width height\n# maxval next\n1\n"
    path = write_map(tmp_path, [[0, 1, 1]], header=header)
    assert ex.read_nav2_map(path).occupancy.tolist() == [[100, 0, 0]]
    header = b"P5 2 1 100\n"
    path = write_map(tmp_path, [[90, 20]], header=header, name="m100")
    assert ex.read_nav2_map(path).occupancy.tolist() == [[0, 100]]


def test_ascii_pgm(tmp_path):
    (tmp_path / "a.pgm").write_bytes(b"P2\n2 2\n255\n0 254 # comment\n205 206\n")
    path = tmp_path / "a.yaml"
    path.write_text("image: a.pgm\nresolution: 1\norigin: [0, 0, 0]\nnegate: 0\n"
                    "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    assert ex.read_nav2_map(path).occupancy.tolist() == [[-1, 0], [100, 0]]


def test_negate_swaps_black_and_white(tmp_path):
    path = write_map(tmp_path, [[0, 255, 205, 40]], negate=1)
    assert ex.read_nav2_map(path).occupancy.tolist() == [[0, 100, 100, 0]]
    path = write_map(tmp_path, [[0, 255]], negate="true", name="b")
    assert ex.read_nav2_map(path).occupancy.tolist() == [[0, 100]]


def test_scale_mode_is_linear_between_thresholds(tmp_path):
    path = write_map(tmp_path, [[0, 60, 100, 128, 150, 170, 200, 205, 254]], mode="scale")
    loaded = ex.read_nav2_map(path)
    assert loaded.mode == "scale"
    # occ = 1 - px/255; rint((occ - 0.196) / (0.65 - 0.196) * 100) between the thresholds
    assert loaded.occupancy.tolist() == [[100, 100, 91, 67, 48, 30, 4, 0, 0]]


def test_raw_mode_keeps_0_to_100(tmp_path):
    path = write_map(tmp_path, [[0, 1, 57, 100, 101, 254, 255]], mode="raw", negate=1)
    assert ex.read_nav2_map(path).occupancy.tolist() == [[0, 1, 57, 100, -1, -1, -1]]


def test_mode_is_case_insensitive_and_validated(tmp_path):
    path = write_map(tmp_path, [[0, 254]], mode="Trinary")
    assert ex.read_nav2_map(path).occupancy.tolist() == [[100, 0]]
    path = write_map(tmp_path, [[0, 254]], mode="fancy", name="bad")
    with pytest.raises(MapFileError, match="mode"):
        ex.read_nav2_map(path)


def test_png_with_alpha_follows_map_server(tmp_path):
    cv2 = pytest.importorskip("cv2")
    gray = np.array([[0, 254, 205]], np.uint8)
    cv2.imwrite(str(tmp_path / "g.png"), gray)
    bgra = np.zeros((1, 3, 4), np.uint8)
    bgra[0, :, :3] = gray[0, :, None]
    bgra[0, :, 3] = 255
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    for name, mode, expected in [("g", "trinary", [100, 0, -1]),
                                 # trinary averages opaque alpha in: 205 -> (3*205 + 255)/4 = free
                                 ("a", "trinary", [100, 0, 0]), ("a", "scale", [100, 0, 0])]:
        path = tmp_path / f"{name}_{mode}.yaml"
        path.write_text(f"image: {name}.png\nmode: {mode}\nresolution: 0.05\norigin: [0, 0, 0]\n"
                        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
        assert ex.read_nav2_map(path).occupancy.tolist() == [expected], (name, mode)
    bgra[0, 1, 3] = 128  # not opaque -> unknown in scale mode
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    assert ex.read_nav2_map(tmp_path / "a_scale.yaml").occupancy.tolist() == [[100, -1, 0]]


def test_raw_mode_rounds_the_channel_mean(tmp_path):
    cv2 = pytest.importorskip("cv2")
    bgr = np.array([[[11, 11, 10], [10, 10, 11], [60, 60, 61]]], np.uint8)  # means 10.67, 10.33, 60.33
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    path = tmp_path / "c.yaml"
    path.write_text("image: c.png\nmode: raw\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\n"
                    "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    assert ex.read_nav2_map(path).occupancy.tolist() == [[11, 10, 60]]


# --- keepout mask and costmap -------------------------------------------------------------------


def test_keepout_mask_marks_exactly_the_glass_cells(tmp_path):
    grid = make_grid()
    ex.write_keepout_mask(grid, tmp_path / "glass_mask.yaml")
    _, _, image = parse_p5((tmp_path / "glass_mask.pgm").read_bytes())
    assert np.array_equal(image == 0, grid.glass_mask()[::-1])
    assert set(np.unique(image).tolist()) == {0, 205}
    mask = ex.read_nav2_map(tmp_path / "glass_mask.yaml").occupancy
    expected = np.where(grid.glass_mask(), 100, -1)
    assert np.array_equal(mask, expected)
    assert (mask == 100).sum() == 1  # the obstacle at (0, 1) is not in the mask


def test_keepout_mask_with_free_background(tmp_path):
    grid = make_grid()
    ex.write_keepout_mask(grid, tmp_path / "k.yaml", background="free")
    mask = ex.read_nav2_map(tmp_path / "k.yaml").occupancy
    assert np.array_equal(mask, np.where(grid.glass_mask(), 100, 0))
    with pytest.raises(InputError):
        ex.write_keepout_mask(grid, tmp_path / "k.yaml", background="grey")


def test_costmap_files_serve_as_nav2_publishes_the_costs(tmp_path):
    grid = make_grid()
    config = CostmapConfig(inscribed_radius_m=0.05, inflation_radius_m=0.15)
    from glassnav.costmap import costmap_from_grid

    cost = costmap_from_grid(grid, config)
    assert cost[0, 1] == 254 and cost[3, 2] == 254  # obstacle and glass
    assert cost[0, 0] == 253 and cost[0, 3] == 152  # 1 and 2 cells from the obstacle
    assert cost[1, 3] == 255 and cost[2, 0] == 255  # unknown, inflated cost below 253
    ex.write_costmap(grid, config, tmp_path / "costmap.yaml")
    doc = yaml.safe_load((tmp_path / "costmap.yaml").read_text())
    assert doc["mode"] == "raw" and doc["origin"] == [-1.0, 2.0, 0.0] and doc["resolution"] == 0.05
    # what map_server serves: lethal 100, inscribed 99, 152 -> 1 + 97 * 151 // 251 = 59, unknown -1
    served = ex.read_nav2_map(tmp_path / "costmap.yaml").occupancy
    assert served[0, 1] == served[3, 2] == 100 and served[0, 0] == 99 and served[0, 3] == 59
    assert served[1, 3] == served[2, 0] == -1
    assert np.array_equal(served, costmap_to_occupancy_values(cost))
    _, _, image = parse_p5((tmp_path / "costmap.pgm").read_bytes())
    assert image.max() == 255 and set(np.unique(image)) <= set(range(101)) | {255}


# --- npz ----------------------------------------------------------------------------------------


def test_npz_round_trip_is_bit_exact(tmp_path):
    grid = make_grid()
    config = {"costmap": {"inscribed_radius_m": 0.22}, "glass": True}
    path = ex.save_npz(grid, tmp_path / "map.npz", config_dict=config)
    loaded = ex.load_npz(path)
    for name in ("log_odds", "glass", "observed"):
        a, b = getattr(grid, name), getattr(loaded, name)
        assert a.dtype == b.dtype and np.array_equal(a, b)
    for name in ("origin_xy_m", "resolution_m", "occupied_logodds", "free_logodds",
                 "glass_threshold"):
        assert getattr(loaded, name) == getattr(grid, name)
    assert ex.read_npz_config(path) == config
    with np.load(path, allow_pickle=False) as npz:
        assert npz["config_json"].shape == () and npz["config_json"].dtype.kind == "U"
        assert json.loads(str(npz["config_json"])) == config
    assert np.array_equal(loaded.occupancy(), grid.occupancy())


def test_npz_without_config(tmp_path):
    path = ex.save_npz(make_grid(), tmp_path / "m.npz")
    assert ex.read_npz_config(path) is None
    with pytest.raises(InputError):
        ex.save_npz(make_grid(), tmp_path / "x.npz", config_dict={"bad": object()})


def test_malformed_npz_raises_map_file_error(tmp_path):
    grid = make_grid()
    good = {"log_odds": grid.log_odds, "glass": grid.glass, "observed": grid.observed,
            "origin_xy_m": np.array([-1.0, 2.0]), "resolution_m": np.array(0.05),
            "occupied_logodds": np.array(0.6), "free_logodds": np.array(-1.4),
            "glass_threshold": np.array(0.5)}
    cases = {"missing": {k: v for k, v in good.items() if k != "glass"},
             "shape": {**good, "glass": np.zeros((4, 5), np.float32)},
             "observed_dtype": {**good, "observed": np.ones((5, 4), np.uint8)},
             "origin": {**good, "origin_xy_m": np.array([1.0, 2.0, 3.0])},
             "resolution": {**good, "resolution_m": np.array(-0.05)},
             "version": {**good, "format_version": np.array(ex.NPZ_FORMAT_VERSION + 1)},
             "log_odds_int": {**good, "log_odds": np.zeros((5, 4), np.int8)},
             "scalar_nan": {**good, "glass_threshold": np.array(np.nan)}}
    what = {"missing": "missing array", "shape": "glass must be float with shape", "observed_dtype": "observed must be bool",
            "origin": "origin_xy_m must be 2 finite", "resolution": "resolution_m must be positive",
            "version": "newer than this glassnav reads", "log_odds_int": "log_odds must be a 2D float",
            "scalar_nan": "glass_threshold must be a finite float"}
    for name, arrays in cases.items():
        np.savez(tmp_path / f"{name}.npz", **arrays)
        with pytest.raises(MapFileError, match=what[name]):
            ex.load_npz(tmp_path / f"{name}.npz")
    np.savez(tmp_path / "config_list.npz", **good, config_json=np.array(["{}"]))
    np.savez(tmp_path / "config_text.npz", **good, config_json=np.array("{not json"))
    with pytest.raises(MapFileError, match="config_json must be a 0-d unicode array"):
        ex.read_npz_config(tmp_path / "config_list.npz")
    with pytest.raises(MapFileError, match="config_json is not valid JSON"):
        ex.read_npz_config(tmp_path / "config_text.npz")
    np.savez(tmp_path / "pickled.npz", **{**good, "log_odds": np.array([None, 1], dtype=object)},
             allow_pickle=True)
    (tmp_path / "garbage.npz").write_bytes(b"not a zip at all")
    np.save(tmp_path / "array.npy", np.zeros(3))
    for name in ("pickled.npz", "garbage.npz", "array.npy", "absent.npz"):
        with pytest.raises(MapFileError, match=name.split(".")[0]):
            ex.load_npz(tmp_path / name)


# --- malformed nav2 files -----------------------------------------------------------------------


@pytest.mark.parametrize("yaml_text, what", [
    ("image: [unclosed\n", "YAML"),
    ("- just\n- a list\n", "mapping"),
    ("resolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.2\n",
     "image"),
    ("image: m.pgm\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.2\n",
     "resolution"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0]\nnegate: 0\noccupied_thresh: 0.65\n"
     "free_thresh: 0.2\n", "origin"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\noccupied_thresh: 0.65\nfree_thresh: 0.2\n",
     "negate"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\nfree_thresh: 0.2\n",
     "occupied_thresh"),
    ("image: gone.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\n"
     "free_thresh: 0.2\n", "gone.pgm"),
    ("image: m.pgm\nresolution: 0\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.2\n",
     "'resolution' must be positive"),
    ("image: m.pgm\nresolution: fine\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\n"
     "free_thresh: 0.2\n", "'resolution' must be a finite number, got 'fine'"),
    ("image: m.pgm\nresolution: .nan\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\n"
     "free_thresh: 0.2\n", "'resolution' must be a finite number"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, true, 0]\nnegate: 0\noccupied_thresh: 0.65\n"
     "free_thresh: 0.2\n", "'origin' must be a finite number"),
])
def test_malformed_yaml_raises_map_file_error(tmp_path, yaml_text, what):
    (tmp_path / "m.pgm").write_bytes(b"P5\n1 1\n255\n\x00")
    path = tmp_path / "m.yaml"
    path.write_text(yaml_text)
    with pytest.raises(MapFileError, match=what) as info:
        ex.read_nav2_map(path)
    assert "m.yaml" in str(info.value) or "gone.pgm" in str(info.value)


def test_map_yaml_that_is_not_text_or_not_a_file_raises_map_file_error(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_bytes(b"image: m.pgm\n\xff\xfe resolution: 0.05\n")
    with pytest.raises(MapFileError, match="m.yaml: map YAML is not UTF-8"):
        ex.read_nav2_map(path)
    (tmp_path / "dir.yaml").mkdir()
    with pytest.raises(MapFileError, match="dir.yaml: cannot read map YAML"):
        ex.read_nav2_map(tmp_path / "dir.yaml")


def test_map_yaml_reads_yaml_1_2_floats(tmp_path):
    """PyYAML (YAML 1.1) reads ``5e-2`` as a string; map_server's parser takes it as 0.05."""
    ex.write_nav2_map(make_grid(), tmp_path / "m.yaml")
    text = (tmp_path / "m.yaml").read_text()
    lines = [("resolution: 5e-2" if line.startswith("resolution:") else line) for line in text.splitlines()]
    (tmp_path / "m.yaml").write_text("\n".join(lines) + "\n")
    assert ex.read_nav2_map(tmp_path / "m.yaml").resolution_m == 0.05


@pytest.mark.parametrize("image_bytes, what", [
    (b"P5\n4 2\n255\n\x00\x01\x02", "truncated"),
    (b"P5\n4 2\n", "maxval"),
    (b"P5\n0 2\n255\n", "not valid"),
    (b"P5\n2 1\n7\n\x00\x09", "exceeds maxval"),
    (b"P2\n2 2\n255\n1 2 3\n", "truncated"),
    (b"\x00\x01garbage", "image"),
])
def test_malformed_image_raises_map_file_error(tmp_path, image_bytes, what):
    (tmp_path / "m.pgm").write_bytes(image_bytes)
    path = tmp_path / "m.yaml"
    path.write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\n"
                    "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    with pytest.raises(MapFileError, match=what) as info:
        ex.read_nav2_map(path)
    assert "m.pgm" in str(info.value)


def test_bad_arguments_raise_input_error(tmp_path):
    grid = make_grid()
    with pytest.raises(InputError):
        ex.write_nav2_map(grid, tmp_path / "map.txt")
    with pytest.raises(InputError):
        ex.write_nav2_map(grid, tmp_path / "map.yaml", image_name="sub/map.pgm")
    with pytest.raises(InputError):
        ex.write_nav2_map(grid, tmp_path / "map.yaml", image_name="map.png")
    with pytest.raises(InputError):
        ex.load_map(tmp_path / "map.txt")
    with pytest.raises(InputError):
        ex.write_all(grid, CostmapConfig(), tmp_path, stem="../escape")
    import dataclasses

    with pytest.raises(InputError):
        ex.write_nav2_map(dataclasses.replace(grid, resolution_m=0.0), tmp_path / "z.yaml")
    with pytest.raises(InputError):
        ex.write_nav2_map(dataclasses.replace(grid, glass=np.zeros((2, 2), np.float32)),
                          tmp_path / "z.yaml")
    for field, value, what in [("log_odds", np.zeros((0, 4), np.float32), "non-empty 2D"),
                               ("observed", np.ones((5, 4), np.uint8), "observed must be bool"),
                               ("log_odds", np.zeros((5, 4), np.int16), "log_odds must be a float"),
                               ("origin_xy_m", (0.0, np.inf), "origin_xy_m must be 2 finite")]:
        with pytest.raises(InputError, match=what):
            ex.write_nav2_map(dataclasses.replace(grid, **{field: value}), tmp_path / "z.yaml")
    assert not (tmp_path / "z.yaml").exists()


# --- atomic writes and bundles ------------------------------------------------------------------


def test_atomic_write_replaces_whole_and_leaves_no_temp_files(tmp_path):
    target = tmp_path / "map.pgm"
    target.write_bytes(b"x" * 100_000)
    ex.write_nav2_map(make_grid(), tmp_path / "map.yaml")
    assert len(target.read_bytes()) == len(b"P5\n4 5\n255\n") + 20
    assert sorted(os.listdir(tmp_path)) == ["map.pgm", "map.yaml"]


def test_failed_atomic_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "f.bin"
    target.write_bytes(b"old contents")

    def explode(f):
        f.write(b"half")
        raise RuntimeError("disk gone")

    with pytest.raises(RuntimeError):
        ex.atomic_write(target, explode)
    assert target.read_bytes() == b"old contents"
    assert os.listdir(tmp_path) == ["f.bin"]
    ex.atomic_write(target, lambda f: f.write(b"new"))
    assert target.read_bytes() == b"new" and os.listdir(tmp_path) == ["f.bin"]


def test_write_all_and_load_map(tmp_path):
    grid = make_grid()
    out = tmp_path / "out" / "run1"
    paths = ex.write_all(grid, CostmapConfig(), out, stem="lab", config_dict={"glass": True})
    assert set(paths) == {"map_yaml", "map_image", "keepout_yaml", "keepout_image",
                          "costmap_yaml", "costmap_image", "npz"}
    assert sorted(os.listdir(out)) == ["costmap.pgm", "costmap.yaml", "glass_mask.pgm",
                                       "glass_mask.yaml", "lab.npz", "lab.pgm", "lab.yaml"]
    assert all(p.is_file() and p.parent == out for p in paths.values())
    nav2 = ex.load_map(paths["map_yaml"])
    assert isinstance(nav2, ex.Nav2Map) and np.array_equal(nav2.occupancy, EXPECTED_OCCUPANCY)
    again = ex.load_map(paths["npz"])
    assert isinstance(again, GridMap) and np.array_equal(again.log_odds, grid.log_odds)
    assert ex.read_npz_config(paths["npz"]) == {"glass": True}


def test_atomic_write_all_renames_nothing_when_one_file_fails(tmp_path):
    first, second = tmp_path / "a.pgm", tmp_path / "a.yaml"
    first.write_bytes(b"old image")
    second.write_bytes(b"old yaml")

    def explode(f):
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        ex.atomic_write_all([(first, lambda f: f.write(b"new image")), (second, explode)])
    assert first.read_bytes() == b"old image" and second.read_bytes() == b"old yaml"
    assert sorted(os.listdir(tmp_path)) == ["a.pgm", "a.yaml"]


def test_write_all_with_a_bad_costmap_config_replaces_no_file(tmp_path):
    grid = make_grid()
    ex.write_all(grid, CostmapConfig(), tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    import dataclasses

    moved = dataclasses.replace(grid, origin_xy_m=(5.0, 5.0), log_odds=np.full((5, 4), 3.0, np.float32))
    with pytest.raises(ConfigError):
        ex.write_all(moved, CostmapConfig(inscribed_radius_m=1.0, inflation_radius_m=0.5), tmp_path)
    with pytest.raises(InputError, match="costmap_config"):
        ex.write_all(moved, None, tmp_path)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_grid_checks_cover_what_load_npz_asks(tmp_path):
    import dataclasses

    grid = make_grid()
    for field, value in [("glass_threshold", float("nan")), ("occupied_logodds", "0.6"),
                         ("free_logodds", None), ("log_odds", [[0.0]]), ("origin_xy_m", "ab")]:
        with pytest.raises(InputError, match=field):
            ex.save_npz(dataclasses.replace(grid, **{field: value}), tmp_path / "m.npz")
    for call in (lambda: ex.write_nav2_map(None, tmp_path / "m.yaml"),
                 lambda: ex.save_npz(None, tmp_path / "m.npz"),
                 lambda: ex.write_costmap(None, CostmapConfig(), tmp_path / "c.yaml")):
        with pytest.raises(InputError, match="grid must be a glassnav GridMap"):
            call()
    assert os.listdir(tmp_path) == []
    # an integer resolution is a number too, and the file it writes reads back
    ex.save_npz(dataclasses.replace(grid, resolution_m=np.int64(1)), tmp_path / "m.npz")
    assert ex.load_npz(tmp_path / "m.npz").resolution_m == 1.0


def test_keepout_margin_marks_every_cell_centre_within_it(tmp_path):
    from glassnav.costmap import INSCRIBED_COST, LETHAL_COST, costmap_from_grid

    glass = np.zeros((21, 21), np.float32)
    glass[10, 10] = 2.0
    grid = GridMap(log_odds=np.zeros((21, 21), np.float32), glass=glass, observed=np.ones((21, 21), bool),
                   origin_xy_m=(0.0, 0.0), resolution_m=0.05, occupied_logodds=0.619, free_logodds=-1.409,
                   glass_threshold=0.5)
    rows, cols = np.mgrid[0:21, 0:21]
    for margin_m in (0.0, 0.05, 0.22, 0.25):
        ex.write_keepout_mask(grid, tmp_path / "k.yaml", margin_m=margin_m)
        mask = ex.read_nav2_map(tmp_path / "k.yaml").occupancy == 100
        within = np.hypot(rows - 10, cols - 10) * 0.05 <= margin_m  # the costmap's own test, rounding and all
        assert np.array_equal(mask, within), margin_m
    assert int(within.sum()) == 81  # 0.25 m = 5 cells: the lattice points of a disc of radius 5
    for bad in (-0.1, float("nan"), "0.2", True):
        with pytest.raises(InputError, match="margin_m"):
            ex.write_keepout_mask(grid, tmp_path / "k.yaml", margin_m=bad)
    ex.write_keepout_mask(grid, tmp_path / "k.yaml", margin_m=np.float32(0.1))  # a numpy number is a number
    # write_all keeps the robot centre out of exactly the costmap's inscribed band around the glass
    for inscribed_m in (0.1, 0.15, 0.22, 0.35):
        config = CostmapConfig(inscribed_radius_m=inscribed_m, inflation_radius_m=0.55)
        paths = ex.write_all(grid, config, tmp_path / "all")
        mask = ex.read_nav2_map(paths["keepout_yaml"]).occupancy == 100
        assert np.array_equal(mask, np.isin(costmap_from_grid(grid, config), (INSCRIBED_COST, LETHAL_COST))), inscribed_m
    with pytest.raises(ConfigError, match="inscribed_radius_m"):
        ex.write_all(grid, CostmapConfig(inscribed_radius_m=-0.1), tmp_path / "all")


def test_write_json_is_strict_json(tmp_path):
    ex.write_json(tmp_path / "s.json", {"ms": float("nan"), "rows": [1.5, float("inf"), {"x": -float("inf")}]})
    text = (tmp_path / "s.json").read_text()
    assert json.loads(text, parse_constant=lambda c: pytest.fail(c)) == {"ms": None, "rows": [1.5, None, {"x": None}]}
