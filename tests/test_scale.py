"""Long-session bench (glassnav/scale.py): the rows it measures and the verdicts it writes."""

import numpy as np

from glassnav.scale import big_map_cost, long_session, scale_markdown


def _row(frames, ms, grid_mb=1.0, tiles=4):
    return {"frames": frames, "update_ms": ms, "rss_mb": 100.0, "grid_mb": grid_mb, "tiles": tiles,
            "tile_area_m2": tiles * 10.24, "tracks": tiles // 2}


def _result(route_ms, loop_ms, reference_ms=None):
    marks = (1000, 5000, 10000)
    route = [_row(m, t, grid_mb=m / 100, tiles=m // 10) for m, t in zip(marks, route_ms)]
    for r, ref in zip(route, reference_ms or ()):
        r.update(reference_ms=ref, vs_reference=r["update_ms"] / ref)
    return {"total": marks[-1], "segment_frames": 60, "scene": "glass_door_corridor", "size": "320x240", "shift_m": 15.5,
            "route": route,
            "loop": [_row(m, t) for m, t in zip(marks, loop_ms)],
            "big_map": {"side_m": 10.0, "resolution_m": 0.05, "cells": 40000, "tiles": 4, "grid_mb": 0.5, "rss_mb": 0.6,
                        "snapshot_s": 0.01, "export_s": 0.1, "files_mb": 0.2}}


def test_markdown_verdict_and_noise():
    flat = scale_markdown(_result((4.0, 4.2, 4.4), (4.0, 4.5, 5.0)), "cmd", "machine", "2026-01-01")
    assert "1.10x (flat, 1.2x or less: yes)" in flat
    assert "ranged 4.00 to 5.00 ms (1.25x)" in flat
    growing = scale_markdown(_result((4.0, 5.0, 6.0), (4.0, 4.0, 4.0)), "cmd", "machine", "2026-01-01")
    assert "1.50x (flat, 1.2x or less: NO)" in growing
    assert growing.count("| route |") == 3 and growing.count("| loop |") == 3
    assert "| route | 10000 | 6.00 | - | - | 100 | 100.0 | 1000 | 10240 | 500 |" in growing


def test_markdown_judges_growth_against_the_reference():
    """A slower machine late in the run slows the route and its reference alike: not growth."""
    loaded = scale_markdown(_result((4.0, 5.0, 6.0), (4.0, 4.0, 4.0), reference_ms=(4.0, 5.0, 5.8)),
                            "cmd", "machine", "2026-01-01")
    assert "against the reference, at 10000 frames against 1000: 1.03x (flat, 1.2x or less: yes)" in loaded
    assert "| route | 10000 | 6.00 | 5.80 | 1.034 |" in loaded
    growing = scale_markdown(_result((4.0, 5.0, 6.0), (4.0, 4.0, 4.0), reference_ms=(4.0, 4.0, 4.0)),
                             "cmd", "machine", "2026-01-01")
    assert "1.50x (flat, 1.2x or less: NO)" in growing


def test_long_session_rows_at_marks():
    from glassnav.evaluation import render_frames, rig_config
    from glassnav.glass_costmap import GlassCostmap
    from glassnav.sim.library import builtin

    rig, segment = render_frames(builtin("glass_door_corridor"), (160, 120), 4)
    costmap, reference = GlassCostmap(rig_config(rig)), GlassCostmap(rig_config(rig))
    rows = long_session(costmap, segment, total=10, shift_m=20.0, window=4, marks=(4, 10), reference=reference)
    assert [r["frames"] for r in rows] == [4, 10]
    assert costmap.frames == 10
    # The route shifts each pass 20 m along x: the map holds more tiles after three passes than after one.
    assert rows[1]["tiles"] > rows[0]["tiles"]
    assert rows[1]["tile_area_m2"] > rows[0]["tile_area_m2"]
    assert all(r["update_ms"] > 0 and np.isfinite(r["update_ms"]) for r in rows)
    assert rows[1]["tracks"] == len(costmap.tracker.tracks)
    # The reference saw the same frames unshifted: the same first pass, then passes over the same ground.
    assert reference.frames == 10 and reference.grid.tile_count < costmap.grid.tile_count
    assert all(r["vs_reference"] == r["update_ms"] / r["reference_ms"] for r in rows)


def test_big_map_allocates_every_tile():
    # 10 m at 0.05 m is 200 cells a side: four 64-cell tiles a side, 16 tiles of 4096 cells.
    out = big_map_cost(side_m=10.0, resolution_m=0.05)
    assert out["tiles"] == 16 and out["cells"] == 16 * 64 * 64
    assert out["grid_mb"] > 16 * 64 * 64 * 4 / 2**20  # at least the float32 log-odds layer
    assert out["files_mb"] > 0
