import numpy as np
import pytest

from glassnav.config import GridConfig
from glassnav.grid import OccupancyGrid, RadarBeam
from glassnav.gridmap import FREE, OCCUPIED, UNKNOWN
from glassnav.scan import Scan

CFG = GridConfig()


def _scan(end_x: float, hit: bool = True, y: float = 0.02) -> Scan:
    return Scan(np.array([0.02, y]), np.array([[end_x, y]]), np.array([hit]), 1.0)


def _pane(x: float = 2.02, y: float = 0.02) -> np.ndarray:
    return np.array([[x, y, 0.5]])


def _state(grid: OccupancyGrid, x: float, y: float = 0.02) -> int:
    m = grid.to_map()
    r, c = m.cell_of(np.array([[x, y]]))[0]
    return int(m.occupancy()[r, c])


def test_a_ray_clears_free_cells_marks_its_end_and_spares_glass():
    grid = OccupancyGrid(CFG, glass=True)
    grid.integrate(_scan(4.02), _pane(), None)  # the pane is seen once
    for _ in range(10):  # then the camera looks through it at the wall behind, many times
        grid.integrate(_scan(4.02), np.zeros((0, 3)), None)
    assert _state(grid, 1.02) == FREE
    assert _state(grid, 2.02) == OCCUPIED  # glass held against 10 clearing rays
    assert _state(grid, 3.02) == FREE  # behind the pane the camera really sees free space
    assert _state(grid, 4.02) == OCCUPIED
    assert _state(grid, 6.02) == UNKNOWN
    m = grid.to_map()
    r, c = m.cell_of(np.array([[2.02, 0.02]]))[0]
    assert m.glass[r, c] == pytest.approx(CFG.glass_hit)
    assert m.log_odds[r, c] == 0.0  # no miss was applied to the glass cell


def test_glass_points_outside_the_height_band_are_not_obstacles():
    grid = OccupancyGrid(CFG, glass=True)
    floor, ceiling, pane = [2.02, 0.02, 0.01], [3.02, 0.02, 2.5], [2.52, 0.02, 0.5]  # band 0.05 .. 1.80 m
    grid.integrate(_scan(4.02), np.array([floor, ceiling, pane]), None)
    m = grid.to_map()
    held = {x: float(m.glass[tuple(m.cell_of(np.array([[x, 0.02]]))[0])]) for x in (2.02, 2.52, 3.02)}
    assert held == {2.02: 0.0, 2.52: pytest.approx(CFG.glass_hit), 3.02: 0.0}


def test_a_ray_clears_every_cell_it_crosses():
    grid = OccupancyGrid(CFG, glass=False)
    grid.integrate(_scan(3.02), np.zeros((0, 3)), None)
    m = grid.to_map()
    row = m.cell_of(np.array([[1.0, 0.02]]))[0, 0]
    c0, c1 = m.cell_of(np.array([[0.02, 0.02], [3.02, 0.02]]))[:, 1]
    assert np.allclose(m.log_odds[row, c0:c1], CFG.miss) and m.log_odds[row, c1] == pytest.approx(CFG.hit)
    assert c1 - c0 == 60  # 3 m of 5 cm cells, none skipped


def test_without_glass_handling_the_pane_is_cleared():
    grid = OccupancyGrid(CFG, glass=False)
    grid.integrate(_scan(4.02), _pane(), None)
    for _ in range(10):
        grid.integrate(_scan(4.02), np.zeros((0, 3)), None)
    assert _state(grid, 2.02) == FREE


def test_log_odds_follow_octomap_updates_and_clamp():
    grid = OccupancyGrid(CFG, glass=False)
    grid.integrate(_scan(1.02), np.zeros((0, 3)), None)
    m = grid.to_map()
    (r0, c0), (r1, c1) = m.cell_of(np.array([[0.52, 0.02], [1.02, 0.02]]))
    assert m.log_odds[r0, c0] == pytest.approx(-0.41)
    assert m.log_odds[r1, c1] == pytest.approx(0.85)
    for _ in range(20):
        grid.integrate(_scan(1.02), np.zeros((0, 3)), None)
    m = grid.to_map()
    assert m.log_odds[r0, c0] == pytest.approx(-2.0)
    assert m.log_odds[r1, c1] == pytest.approx(3.5)


def test_free_end_clears_without_marking():
    grid = OccupancyGrid(CFG, glass=False)
    grid.integrate(_scan(1.02, hit=False), np.zeros((0, 3)), None)
    m = grid.to_map()
    assert m.log_odds.max() <= 0  # nothing marked, not even the ray's end
    r, c = m.cell_of(np.array([[0.52, 0.02]]))[0]
    assert m.log_odds[r, c] == pytest.approx(CFG.miss)  # the cells on the way are cleared
    assert (m.log_odds < 0).sum() >= 18  # about 1 m of 5 cm cells


def test_a_ray_never_clears_the_cell_it_ends_in():
    """A ray without a hit ends on what it saw past obstacle_max_range_m (a wall 4.6 m away, driving
    off): the wall's cell keeps what nearer frames said of it; the cells before it are cleared."""
    grid = OccupancyGrid(CFG, glass=False)
    for _ in range(3):
        grid.integrate(_scan(4.02), np.zeros((0, 3)), None)
    assert _state(grid, 4.02) == OCCUPIED
    for _ in range(10):
        grid.integrate(Scan(np.array([-0.58, 0.02]), np.array([[4.02, 0.02]]), np.array([False]), 1.0),
                       np.zeros((0, 3)), None)
    assert _state(grid, 4.02) == OCCUPIED and _state(grid, 3.97) == FREE and _state(grid, -0.3) == FREE


def _beam(ranges):
    return RadarBeam(origin_m=np.array([0.02, 0.02, 0.3]), boresight=np.array([1.0, 0.0, 0.0]),
                     ranges_m=tuple(ranges), min_range_m=0.76, max_range_m=12.0)


def test_glass_is_released_only_when_the_radar_sees_past_it():
    grid = OccupancyGrid(CFG, glass=True)
    for _ in range(5):
        grid.integrate(_scan(4.02), _pane(), _beam([2.0]))
    # The pane still reflects: no release however long it lasts.
    for _ in range(20):
        grid.integrate(_scan(4.02), np.zeros((0, 3)), _beam([2.0, 4.0]))
    assert _state(grid, 2.02) == OCCUPIED
    # No reflector at all (pane at an oblique angle, say) is no evidence either.
    for _ in range(20):
        grid.integrate(_scan(4.02), np.zeros((0, 3)), _beam([]))
    assert _state(grid, 2.02) == OCCUPIED
    # The door opened: the radar's nearest reflector is the wall behind. Released after a few frames.
    needed = int(np.ceil((CFG.glass_clamp_max - CFG.glass_threshold) / CFG.glass_release))
    for _ in range(needed - 1):
        grid.integrate(_scan(4.02), np.zeros((0, 3)), _beam([4.0]))
    assert _state(grid, 2.02) == OCCUPIED
    for _ in range(2):
        grid.integrate(_scan(4.02), np.zeros((0, 3)), _beam([4.0]))
    assert grid.to_map().glass_mask().sum() == 0
    # Released, the cell is ordinary space again: depth clears it like any other (4 misses to free).
    for _ in range(4):
        grid.integrate(_scan(4.02), np.zeros((0, 3)), _beam([4.0]))
    assert _state(grid, 2.02) == FREE


def test_release_reaches_both_sides_of_a_tile_boundary_with_no_depth():
    """A frame with no depth at all (dark, glare): the window still holds the cells either side of the
    specular point, here across the tile boundary at y = 0, and the same 10 cells are released as away
    from it."""
    released = []
    for sy in (0.0, -20.01):
        grid = OccupancyGrid(CFG, glass=True)
        ys = np.arange(-1.0, 1.0, 0.01)
        pane = np.stack([np.full_like(ys, 2.025), sy + ys, np.full_like(ys, 0.5)], 1)
        empty = Scan(np.array([0.0, sy]), np.zeros((0, 2)), np.zeros(0, bool), 1.0)
        for _ in range(3):
            grid.integrate(empty, pane, None, np.array([1.0, 0.0]))
        beam = RadarBeam(np.array([0.0, sy, 0.5]), np.array([1.0, 0.0, 0.0]), (4.0,), 0.76, 12.25)
        for _ in range(5):
            grid.integrate(empty, np.zeros((0, 3)), beam)
        m = grid.to_map()
        rows, cols = np.nonzero(m.observed & (m.glass < 3 * CFG.glass_hit - 1e-6))  # lowered by the release
        released.append(np.round(m.center_of(rows, cols)[:, 1] - sy, 3).tolist())
    for cells in released:  # +-0.25 m of the specular point (y = 0): 10 cells of 5 cm, on both sides
        assert len(cells) == 10 and min(cells) < -0.2 and max(cells) > 0.2


def test_release_ignores_glass_outside_the_central_beam():
    grid = OccupancyGrid(CFG, glass=True)
    side = np.array([[2.02, 1.52, 0.5]])  # 37 degrees off the boresight
    for _ in range(5):
        grid.integrate(_scan(4.02), side, None)
    for _ in range(20):
        grid.integrate(_scan(4.02), np.zeros((0, 3)), _beam([4.0]))
    assert _state(grid, 2.02, 1.52) == OCCUPIED


def test_memory_follows_the_area_seen_not_a_bounding_box():
    grid = OccupancyGrid(CFG, glass=False)
    grid.integrate(_scan(1.0), np.zeros((0, 3)), None)
    near = grid.tile_count
    # A second short observation 100 m away: two small patches, not a 100 m box.
    grid.integrate(Scan(np.array([100.0, 100.0]), np.array([[101.0, 100.0]]), np.array([True]), 1.0),
                   np.zeros((0, 3)), None)
    assert grid.tile_count <= 2 * near
    assert grid.memory_bytes() < 200_000
    m = grid.to_map()  # the dense export still spans both, with unknown between
    assert m.shape[1] * CFG.resolution_m > 100
    assert (m.occupancy() == UNKNOWN).mean() > 0.99


def test_negative_coordinates_map_to_the_right_cells():
    grid = OccupancyGrid(CFG, glass=False)
    grid.integrate(Scan(np.array([0.0, 0.0]), np.array([[-3.01, -2.01]]), np.array([True]), 1.0),
                   np.zeros((0, 3)), None)
    m = grid.to_map()
    r, c = np.argwhere(m.occupancy() == OCCUPIED)[0]
    centre = m.center_of(r, c)
    assert centre == pytest.approx([-3.025, -2.025])


def test_guessed_glass_needs_a_second_frame_and_a_cell_takes_its_strongest_point():
    grid = OccupancyGrid(CFG, glass=True)
    two = np.array([[2.02, 0.02, 0.5], [2.03, 0.03, 0.6]])  # two points in one cell
    grid.integrate(_scan(4.02), two, None, glass_weight=np.array([0.5, 0.3]))
    m = grid.to_map()
    r, c = m.cell_of(np.array([[2.02, 0.02]]))[0]
    assert m.glass[r, c] == pytest.approx(0.5 * CFG.glass_hit)  # the larger weight, not the sum
    assert _state(grid, 2.02) != OCCUPIED  # one guess is not enough to hold the cell
    grid.integrate(_scan(4.02), two[:1], None, glass_weight=np.array([0.5]))
    assert grid.to_map().glass[r, c] == pytest.approx(CFG.glass_hit)
    assert _state(grid, 2.02) == OCCUPIED


def test_a_wide_pane_is_released_only_around_the_radars_specular_point():
    """A 1 m pane at x = 2 m facing the radar (per-point normals towards the sensor, as the tracker
    gives them): an opened door releases the cells within release_lateral_m of the point the radar
    sees, and the rest of the pane, which the radar says nothing about, stays held."""
    grid = OccupancyGrid(CFG, glass=True)
    ys = np.arange(-0.48, 0.53, 0.05)
    pane = np.column_stack([np.full(len(ys), 2.02), ys, np.full(len(ys), 0.5)])
    towards_sensor = np.tile([-1.0, 0.0], (len(ys), 1))
    for _ in range(5):
        grid.integrate(_scan(4.02), pane, None, glass_normal_xy=towards_sensor)
    for _ in range(20):
        grid.integrate(_scan(4.02), np.zeros((0, 3)), _beam([4.0]))
    m = grid.to_map()
    held = {round(float(y), 2): bool(m.glass_mask()[tuple(m.cell_of(np.array([[2.02, y]]))[0])]) for y in ys}
    released = {y for y, h in held.items() if not h}
    assert released and all(abs(y - 0.02) <= CFG.release_lateral_m + 0.05 for y in released)
    assert held[-0.48] and held[0.52]  # far from the specular point: kept
