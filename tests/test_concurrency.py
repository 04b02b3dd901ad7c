"""A planner thread reads snapshots while the sensor thread updates: never a torn read."""

import hashlib
import threading
import time

import numpy as np

from glassnav import GlassCostmap, GlassnavConfig
from glassnav.config import ModelConfig
from glassnav.session import Session
from glassnav.sim.simulate import simulate_session
from tests.conftest import pane_scene


def _digest(grid) -> str:
    h = hashlib.sha1()
    for a in (grid.log_odds, grid.glass, grid.observed, np.asarray(grid.origin_xy_m)):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_snapshots_taken_during_updates_are_whole_frames(tmp_path):
    session = Session.open(simulate_session(pane_scene(), tmp_path / "s", size=(160, 120)))
    frames = [session[i] for i in range(len(session))]
    costmap = GlassCostmap.from_session(session, GlassnavConfig(model=ModelConfig(path="none")))
    after_frame = {_digest(costmap.grid_map())}  # the state before any frame
    seen, errors, stop = [], [], threading.Event()

    def planner():
        try:
            while not stop.is_set():
                seen.append(_digest(costmap.grid_map()))
                costmap.costmap()  # the other readers must not fail either
        except Exception as exc:  # reported below
            errors.append(exc)

    readers = [threading.Thread(target=planner) for _ in range(2)]
    for t in readers:
        t.start()
    deadline = time.monotonic() + 3.0
    rounds = 0
    while time.monotonic() < deadline or rounds == 0:
        for f in frames:  # the same frames again and again: the map keeps changing (log-odds climb)
            costmap.update(f.rgb, f.depth, f.radar, f.world_from_base)
            after_frame.add(_digest(costmap.grid_map()))
        rounds += 1
    stop.set()
    for t in readers:
        t.join()
    assert not errors
    assert len(seen) > 50
    torn = [d for d in seen if d not in after_frame]
    assert not torn, f"{len(torn)} of {len(seen)} snapshots match no whole frame"
