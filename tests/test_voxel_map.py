import numpy as np
import pytest

from glassnav.errors import InputError
from glassnav.voxel_map import VoxelConfig, VoxelMap

# Origin at a voxel centre and surfaces through voxel centres, so no point sits on a voxel face.
ORIGIN = np.array([0.05, 0.05, 0.05])


def plane_x(x_m: float, half_m: float, spacing_m: float = 0.05, centre=(0.0, 0.0)) -> np.ndarray:
    """Points on the plane x = x_m, a square of side 2 * half_m in y, z around ``centre``."""
    v = np.arange(-half_m + spacing_m / 2, half_m, spacing_m)
    y, z = np.meshgrid(v + centre[0], v + centre[1], indexing="ij")
    return np.stack([np.full(y.size, x_m), y.ravel(), z.ravel()], axis=1)


WALL = plane_x(4.05, 1.0)  # y, z in [-1, 1]: 20 x 20 voxels at x index 40
PANE = plane_x(2.05, 0.5)  # y, z in [-0.5, 0.5]: 10 x 10 voxels at x index 20


def at(*xyz):
    return np.array([xyz], float)


def test_wall_is_marked_and_space_in_front_cleared():
    m = VoxelMap(VoxelConfig())
    m.integrate(WALL, ORIGIN)
    lo, _, seen = m.query(np.concatenate([at(4.05, 0.05, 0.05), at(2.05, 0.05, 0.05), at(4.55, 0.05, 0.05)]))
    assert lo.tolist() == pytest.approx([0.85, -0.41, 0.0])
    assert seen.tolist() == [True, True, False]
    for _ in range(4):
        m.integrate(WALL, ORIGIN)
    lo, _, _ = m.query(np.concatenate([at(4.05, 0.05, 0.05), at(2.05, 0.05, 0.05), at(3.95, 0.05, 0.05)]))
    assert lo.tolist() == pytest.approx([3.5, -2.0, -2.0])  # 5 hits clamp at 3.5, 5 misses at -2
    centres, is_glass = m.occupied()
    assert len(centres) == 400 and not is_glass.any()
    assert np.allclose(centres[:, 0], 4.05)


def test_glass_pane_survives_see_through_rays():
    glassy, plain = VoxelMap(VoxelConfig()), VoxelMap(VoxelConfig())
    for _ in range(10):
        glassy.integrate(WALL, ORIGIN, PANE)
        plain.integrate(WALL, ORIGIN)
    q = np.concatenate([at(2.05, 0.05, 0.05), at(2.05, -0.45, 0.45), at(3.05, 0.05, 0.05)])
    lo, glass, _ = glassy.query(q)
    assert lo.tolist() == pytest.approx([0.0, 0.0, -2.0])  # pane never missed; behind it cleared
    assert glass.tolist() == pytest.approx([3.5, 3.5, 0.0])
    centres, is_glass = glassy.occupied()
    assert len(centres) == 500 and is_glass.sum() == 100
    assert np.allclose(centres[is_glass, 0], 2.05)

    lo, glass, _ = plain.query(q)  # no glass points: the pane is cleared like any free space
    assert lo.tolist() == pytest.approx([-2.0, -2.0, -2.0])
    assert len(plain.occupied()[0]) == 400


def test_release_lets_rays_clear_the_pane_again():
    m = VoxelMap(VoxelConfig())
    for _ in range(4):
        m.integrate(WALL, ORIGIN, PANE)  # glass 3.4
    for _ in range(5):
        assert m.release(PANE) == 100  # 3.4 - 5 * 0.6 = 0.4 < 0.5: no longer held
    m.integrate(WALL, ORIGIN)
    lo, glass, _ = m.query(at(2.05, 0.05, 0.05))
    assert glass[0] == pytest.approx(0.4, abs=1e-5) and lo[0] == pytest.approx(-0.41)
    for bad in (float("nan"), -100.0, float("inf"), "0.6", True):
        with pytest.raises(InputError, match="amount"):
            m.release(PANE, amount=bad)
    assert m.query(at(2.05, 0.05, 0.05))[1][0] == pytest.approx(0.4, abs=1e-5)  # unchanged


def test_rays_beyond_max_range_clear_but_do_not_mark():
    m = VoxelMap(VoxelConfig(max_range_m=5.0))
    far = plane_x(6.05, 0.3)
    for _ in range(3):
        m.integrate(far, ORIGIN)
    assert len(m.occupied()[0]) == 0
    lo, _, seen = m.query(np.concatenate([at(4.55, 0.05, 0.05), at(5.55, 0.05, 0.05), at(6.05, 0.05, 0.05)]))
    assert lo.tolist() == pytest.approx([-1.23, 0.0, 0.0])
    assert seen.tolist() == [True, False, False]


def test_negative_coordinates():
    origin = np.array([-50.05, -50.05, -1.05])
    wall = plane_x(-54.05, 0.5, centre=(-50.0, -1.0))
    m = VoxelMap(VoxelConfig())
    for _ in range(3):
        m.integrate(wall, origin)
    centres, _ = m.occupied()
    assert len(centres) == 100
    assert np.allclose(centres[:, 0], -54.05)
    assert centres[:, 1].min() == pytest.approx(-50.45) and centres[:, 1].max() == pytest.approx(-49.55)
    lo, _, _ = m.query(np.concatenate([at(-54.05, -50.05, -1.05), at(-52.05, -50.05, -1.05)]))
    assert lo.tolist() == pytest.approx([2.55, -1.23])


def test_memory_follows_explored_volume():
    m = VoxelMap(VoxelConfig())
    m.integrate(WALL, ORIGIN)
    one = m.block_count
    shift = np.array([102.4, 0.0, 0.0])  # 64 blocks of 1.6 m: same block layout
    m.integrate(WALL + shift, ORIGIN + shift)
    assert one == 12 and m.block_count == 24  # a box spanning both would take > 250 blocks
    assert m.memory_bytes() == 32 * (16 ** 3 * 9 + 24)  # pools at capacity 32 (doubling), 36 KiB a block


def test_ply_export_reads_back(tmp_path):
    import open3d as o3d

    m = VoxelMap(VoxelConfig())
    for _ in range(3):
        m.integrate(WALL, ORIGIN, PANE)
    path = m.export_ply(tmp_path / "map.ply")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply"]  # no temp file left behind
    cloud = o3d.io.read_point_cloud(str(path))
    colours = np.asarray(cloud.colors)
    assert len(cloud.points) == 500
    blue = np.all(np.isclose(colours, [0, 0, 1]), axis=1)
    grey = np.all(np.isclose(colours, 128 / 255), axis=1)
    assert blue.sum() == 100 and grey.sum() == 400
    assert np.allclose(np.asarray(cloud.points)[blue, 0], 2.05)
    labels = o3d.t.io.read_point_cloud(str(path)).point.glass.numpy().ravel()
    assert labels.sum() == 100


def test_an_empty_map_exports_a_valid_ply(tmp_path):
    import open3d as o3d

    path = VoxelMap(VoxelConfig()).export_ply(tmp_path / "empty.ply")
    cloud = o3d.t.io.read_point_cloud(str(path))
    assert len(cloud.point.positions) == 0 and cloud.point.glass.shape == (0, 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.ply"]


def test_to_open3d_voxel_grid():
    m = VoxelMap(VoxelConfig())
    m.integrate(WALL, ORIGIN, PANE)
    grid = m.to_open3d()
    assert len(grid.get_voxels()) == 500
    assert grid.voxel_size == pytest.approx(0.1)


def test_octomap_export(tmp_path):
    pyoctomap = pytest.importorskip("pyoctomap")
    m = VoxelMap(VoxelConfig())
    for _ in range(3):
        m.integrate(WALL, ORIGIN, PANE)
    path = m.export_octomap(tmp_path / "map.bt")
    tree = pyoctomap.OcTree(0.1)
    assert tree.readBinary(str(path))
    wall, pane, free = (tree.search(p) for p in ([4.05, 0.05, 0.05], [2.05, 0.05, 0.05], [3.05, 0.05, 0.05]))
    assert tree.isNodeOccupied(wall) and tree.isNodeOccupied(pane) and not tree.isNodeOccupied(free)


def test_bad_input_shape():
    with pytest.raises(InputError):
        VoxelMap().integrate(np.zeros((5, 2)), ORIGIN)


def test_a_guessed_glass_point_needs_a_second_frame_to_hold():
    """glass_hit 0.85 at weight 0.5 gives 0.425 < threshold 0.5: a single frame's guessed plane is not
    held glass (the 2D grid's rule); two agreeing frames are. A voxel takes its points' largest weight."""
    m = VoxelMap(VoxelConfig())
    half = np.full(len(PANE), 0.5, np.float32)
    m.integrate(WALL, ORIGIN, PANE, half)
    glass = m.query(at(2.05, 0.05, 0.05))[1]
    assert glass[0] == pytest.approx(0.425) and m.occupied()[1].sum() == 0
    m.integrate(WALL, ORIGIN, PANE, half)
    assert m.query(at(2.05, 0.05, 0.05))[1][0] == pytest.approx(0.85) and m.occupied()[1].sum() == 100
    mixed = VoxelMap(VoxelConfig())
    mixed.integrate(WALL, ORIGIN, np.concatenate([PANE, PANE]), np.concatenate([half, np.ones(len(PANE), np.float32)]))
    assert mixed.query(at(2.05, 0.05, 0.05))[1][0] == pytest.approx(0.85)
    for bad in (np.zeros(len(PANE)), np.full(len(PANE), 1.5), np.ones(3)):
        with pytest.raises(InputError, match="glass_weights"):
            m.integrate(WALL, ORIGIN, PANE, bad)
