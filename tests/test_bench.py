"""glassnav.bench: what the benchmark commands measure and how they write docs/benchmarks.md."""

import pytest

from glassnav.bench import _write_section, bench_render, render_markdown, run


def test_render_benchmark_times_the_frames_asked_for():
    result = bench_render(frames=3, sizes=((64, 48),))
    assert result["frames"] == 3 and list(result["sizes"]) == ["64x48"]
    timing = result["sizes"]["64x48"]
    assert timing["camera_ms"] > 0 and timing["radar_ms"] > 0
    assert timing["fps"] == pytest.approx(1e3 / (timing["camera_ms"] + timing["radar_ms"]))
    assert "3 poses" in render_markdown(result, "glassnav bench --frames 3 --only render")
    assert "Scene `office_meeting_room`, 2 poses" in run(None, frames=2, repeats=1, what="render")  # --frames


def test_a_section_is_replaced_in_place_and_the_others_kept(tmp_path):
    doc = tmp_path / "benchmarks.md"
    _write_section(doc, "## A\n\nold a\n")
    _write_section(doc, "## B\n\nb\n")
    _write_section(doc, "## A\n\nnew a\n")
    assert doc.read_text() == "# Benchmarks\n\n## A\n\nnew a\n\n## B\n\nb\n"
    assert not list(tmp_path.glob(".*.tmp"))
