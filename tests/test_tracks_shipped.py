"""The shipped tracks and the held-out family: valid, closed, drivable by the expert through
the real loop; the held-out generator deterministic per seed."""

from __future__ import annotations

import json
from importlib import resources

import numpy as np
import pytest

from sim_harness.expert import ExpertPilot
from sim_harness.generator import turtle_centre_line
from sim_harness.harness import EvalSettings, run_evaluation
from sim_harness.heldout import (
    LENGTH_RANGE_M,
    STREET_MIN_GAP_M,
    heldout_track,
    layout_problems,
)
from sim_harness.track import SHIPPED_TRACKS, Track, TrackError
from sim_harness.track_designs import SHIPPED_DESIGNS, ClosureError, solve_closure
from sim_harness.track_loader import load_track

NEW_TRACKS = ("switchback", "sweeper", "kart", "hillclimb", "paddock")


def turned_degrees(track: Track, window_m: float) -> float:
    """The largest heading change over `window_m` of centre line, in degrees."""
    vectors = np.diff(track.centre_line, axis=0)
    headings = np.unwrap(np.arctan2(vectors[:, 1], vectors[:, 0]))
    steps = max(1, int(window_m / float(np.mean(track.segment_lengths))))
    return float(np.degrees(np.max(np.abs(headings[steps:] - headings[:-steps]))))


@pytest.mark.parametrize("name", SHIPPED_TRACKS)
def test_every_shipped_track_loads_closed_and_fair(name: str) -> None:
    track = load_track(name)
    assert track.closed and track.name == name
    assert np.allclose(track.centre_line[0], track.centre_line[-1])
    assert not layout_problems(track)
    x, y, _ = track.start_pose()
    assert track.on_track(x, y) and not track.collides(x, y, 0.1)


@pytest.mark.parametrize("name", NEW_TRACKS)
def test_shipped_file_is_its_documented_design(name: str) -> None:
    text = resources.files("sim_harness").joinpath(f"tracks/{name}.json").read_text()
    assert json.loads(text) == json.loads(json.dumps(SHIPPED_DESIGNS[name]()))


def test_the_new_tracks_have_their_character() -> None:
    switchback, sweeper, kart, hillclimb, paddock = (load_track(name) for name in NEW_TRACKS)
    # switchback: three hairpins (180 degrees within 4 m), walls both sides
    assert len(switchback.walls) == 2 and turned_degrees(switchback, 4.0) > 170
    # sweeper: long and fast: no bend tighter than 4.5 m, cones, no walls
    assert sweeper.length_m > 100 and 1 / np.max(np.abs(sweeper.curvature)) > 4.5
    assert len(sweeper.cones) > 10 and not sweeper.walls
    # kart: short and tight: most of the lap is in bends
    bends = np.abs(kart.curvature[:-1]) > 0.5
    assert kart.length_m < 50 and np.mean(bends) > 0.5 and len(kart.walls) == 2
    # hillclimb and paddock: hairpins on open ground (180 degrees within 4.5 m), no walls,
    # cones; hillclimb's five hairpins alternate, so it turns both ways by 180 degrees
    for track in (hillclimb, paddock):
        assert not track.walls and len(track.cones) > 20 and turned_degrees(track, 4.5) > 170
        assert track.width_m == 1.4
    hairpin = np.abs(hillclimb.curvature[:-1]) > 1 / 1.5
    assert np.any(hillclimb.curvature[:-1][hairpin] > 0) and np.any(
        hillclimb.curvature[:-1][hairpin] < 0
    )


@pytest.mark.parametrize("name", NEW_TRACKS)
def test_the_expert_laps_each_new_track_cleanly(name: str) -> None:
    result = run_evaluation(EvalSettings(track=name, laps=1, push_m=0.0), ExpertPilot)
    assert result.metrics.laps_completed == 1
    assert result.metrics.deviations == 0


def test_heldout_is_the_same_track_for_the_same_seed() -> None:
    first, again, other = heldout_track(6), heldout_track(6), heldout_track(8)
    assert np.array_equal(first.centre_line, again.centre_line)
    assert all(np.array_equal(a, b) for a, b in zip(first.walls, again.walls, strict=True))
    assert first.start_s_m == again.start_s_m
    assert first.centre_line.shape != other.centre_line.shape or not np.allclose(
        first.centre_line, other.centre_line
    )
    assert np.array_equal(heldout_track(7).cones, heldout_track(7).cones)


@pytest.mark.parametrize("seed", range(6))
def test_heldout_tracks_are_valid_circuits_of_their_kind(seed: int) -> None:
    track = load_track(f"heldout:{seed}")
    assert track.name == f"heldout:{seed}" and track.closed
    assert LENGTH_RANGE_M[0] <= track.length_m <= LENGTH_RANGE_M[1]
    assert not layout_problems(track)
    assert turned_degrees(track, 5.0) > 170  # a hairpin or a switchback
    if seed % 2 == 0:
        assert len(track.walls) == 2 and len(track.cones) == 0
    else:
        assert not track.walls and len(track.cones) > 10
        half = 0.5 * track.width_m
        assert all(abs(track.project(*cone).cross_track_m) > half for cone in track.cones)


@pytest.mark.parametrize("seed", (0, 1))
def test_the_expert_laps_heldout_tracks_through_the_loop(seed: int) -> None:
    result = run_evaluation(EvalSettings(track=f"heldout:{seed}", laps=1, push_m=0.0), ExpertPilot)
    assert result.metrics.laps_completed == 1 and result.metrics.deviations == 0


@pytest.mark.parametrize("spec", ("heldout:x", "heldout:-1", "heldout:1.5"))
def test_bad_heldout_seed_is_one_line(spec: str) -> None:
    with pytest.raises(TrackError) as error:
        load_track(spec)
    assert "\n" not in str(error.value) and "heldout" in str(error.value)


def test_layout_check_finds_a_road_that_meets_itself() -> None:
    # a long narrow loop: the two straights only 1.2 m apart, walls would cross
    centre = turtle_centre_line(
        [("straight", 8.0, 0.0), ("arc", 0.6, 180.0), ("straight", 8.0, 0.0), ("arc", 0.6, 180.0)]
    )[:-1]
    track = Track(name="narrow", centre_line=centre, width_m=1.0, walls=[centre + [0, 0.7]])
    problems = layout_problems(track)
    assert problems and f"{STREET_MIN_GAP_M:.2f} m needed" in problems[0]
    wide = Track(name="wide", centre_line=centre * [1, 3], width_m=1.0, cones=[[4.0, 0.1]])
    assert any("stands on the road" in problem for problem in layout_problems(wide))


def test_closure_refuses_loops_it_cannot_close() -> None:
    with pytest.raises(ClosureError, match="270"):
        solve_closure(
            [
                ("straight", "a", 0.0),
                ("arc", 1.0, 90.0),
                ("straight", "b", 0.0),
                ("arc", 1.0, 180.0),
            ]
        )
    with pytest.raises(ClosureError, match="parallel"):
        solve_closure(
            [
                ("straight", "a", 0.0),
                ("arc", 1.0, 180.0),
                ("straight", "b", 0.0),
                ("arc", 1.0, 180.0),
            ]
        )
    # a rounded rectangle whose last side is too short: the free side would be 0.2 m
    with pytest.raises(ClosureError, match="closes only"):
        solve_closure(
            [
                ("straight", "a", 0.0),
                ("arc", 1.0, 90.0),
                ("straight", "b", 0.0),
                ("arc", 1.0, 90.0),
                ("straight", 3.0, 0.0),
                ("arc", 1.0, 90.0),
                ("straight", 0.2, 0.0),
                ("arc", 1.0, 90.0),
            ]
        )
    pieces = solve_closure(
        [
            ("straight", "a", 0.0),
            ("arc", 1.0, 90.0),
            ("straight", "b", 0.0),
            ("arc", 1.0, 90.0),
            ("straight", 3.0, 0.0),
            ("arc", 1.0, 90.0),
            ("straight", 8.0, 0.0),
            ("arc", 1.0, 90.0),
        ]
    )
    assert pieces[0][1] == pytest.approx(3.0) and pieces[2][1] == pytest.approx(8.0)
