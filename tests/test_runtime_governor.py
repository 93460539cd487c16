"""The safety governor, property-based: whatever the pilot and the world do, commands stay
inside the limits, NaN never passes, slew limits hold, e-stop latches until re-armed."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mac_runtime.governor import (
    BLOCKING_REASONS,
    GovernorInput,
    GovernorState,
    SafetyLimits,
    govern,
)
from mac_runtime.messages import Reason

PILOT_REASONS = {Reason.OK, Reason.CLAMPED, Reason.SLEW}

raw_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-3.0, max_value=3.0),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1.0, -1.0, 1e300]),
)

limits_strategy = st.builds(
    SafetyLimits,
    steering_max=st.floats(min_value=0.01, max_value=1.0),
    throttle_max=st.floats(min_value=0.0, max_value=1.0),
    throttle_min=st.floats(min_value=-1.0, max_value=0.0),
    steering_slew_per_tick=st.floats(min_value=0.001, max_value=2.0),
    throttle_slew_per_tick=st.floats(min_value=0.001, max_value=2.0),
    hold_ticks=st.integers(min_value=0, max_value=3),
)

step_strategy = st.builds(
    dict,
    raw=st.one_of(st.none(), st.tuples(raw_values, raw_values)),
    blocked=st.one_of(st.none(), st.none(), st.none(), st.sampled_from(sorted(BLOCKING_REASONS))),
    deadline_missed=st.booleans(),
    estop=st.integers(0, 20).map(lambda n: n == 0),  # rare
    rearm=st.integers(0, 5).map(lambda n: n == 0),
    link_down=st.integers(0, 20).map(lambda n: n == 0),
)


def run(limits: SafetyLimits, steps: list[dict]) -> list:
    state = GovernorState()
    out = []
    for tick, step in enumerate(steps):
        command, state = govern(state, GovernorInput(tick=tick, **step), limits)
        out.append((step, command, state))
    return out


@settings(max_examples=300, deadline=None)
@given(limits=limits_strategy, steps=st.lists(step_strategy, min_size=1, max_size=60))
def test_commands_never_leave_the_limits(limits: SafetyLimits, steps: list[dict]) -> None:
    for _step, command, _state in run(limits, steps):
        assert math.isfinite(command.steering) and math.isfinite(command.throttle)
        assert -limits.steering_max <= command.steering <= limits.steering_max
        assert limits.throttle_min <= command.throttle <= limits.throttle_max


@settings(max_examples=300, deadline=None)
@given(limits=limits_strategy, steps=st.lists(step_strategy, min_size=1, max_size=60))
def test_a_non_finite_output_never_reaches_the_motors(
    limits: SafetyLimits, steps: list[dict]
) -> None:
    for step, command, _state in run(limits, steps):
        raw = step["raw"]
        if raw is not None and not all(math.isfinite(v) for v in raw):
            # Either an earlier rule already overrode the tick, or NAN did; never the value.
            assert command.reason not in PILOT_REASONS
            if command.reason is Reason.NAN:
                assert (command.steering, command.throttle) == (0.0, 0.0)


@settings(max_examples=300, deadline=None)
@given(limits=limits_strategy, steps=st.lists(step_strategy, min_size=2, max_size=60))
def test_pilot_commands_respect_the_slew_limits(limits: SafetyLimits, steps: list[dict]) -> None:
    previous = (0.0, 0.0)
    tolerance = 1e-12
    for _step, command, _state in run(limits, steps):
        if command.reason in PILOT_REASONS:
            steering_step = abs(command.steering - previous[0])
            assert steering_step <= limits.steering_slew_per_tick + tolerance
            # Away from neutral at most one throttle step; towards neutral any amount.
            if command.throttle * previous[1] < 0:
                assert abs(command.throttle) <= limits.throttle_slew_per_tick + tolerance
            elif abs(command.throttle) > abs(previous[1]):
                assert (
                    abs(command.throttle) - abs(previous[1])
                    <= limits.throttle_slew_per_tick + tolerance
                )
        previous = (command.steering, command.throttle)


@settings(max_examples=300, deadline=None)
@given(limits=limits_strategy, steps=st.lists(step_strategy, min_size=1, max_size=60))
def test_estop_latches_until_rearmed_and_only_then(limits: SafetyLimits, steps: list[dict]) -> None:
    latched = False
    for step, command, state in run(limits, steps):
        if step["estop"]:
            latched = True
        elif latched and step["rearm"]:
            latched = False
        assert state.estop_latched is latched
        if latched:
            assert command.reason is Reason.ESTOP
            assert (command.steering, command.throttle) == (0.0, 0.0)
            assert not command.armed


@settings(max_examples=200, deadline=None)
@given(limits=limits_strategy, steps=st.lists(step_strategy, min_size=1, max_size=60))
def test_every_override_says_why(limits: SafetyLimits, steps: list[dict]) -> None:
    for step, command, _state in run(limits, steps):
        if step["estop"]:
            assert command.reason is Reason.ESTOP
        elif command.reason is Reason.ESTOP:
            continue  # latched from before
        elif step["link_down"]:
            assert command.reason is Reason.LINK_DOWN
        elif step["blocked"] is not None:
            assert command.reason is step["blocked"]
        elif step["deadline_missed"]:
            assert command.reason in (Reason.HOLD, Reason.DEADLINE_MISS)
        elif step["raw"] is None:
            assert command.reason is Reason.INFERENCE_ERROR
        elif not all(math.isfinite(v) for v in step["raw"]):
            assert command.reason is Reason.NAN
        else:
            assert command.reason in PILOT_REASONS
        if command.reason not in PILOT_REASONS | {Reason.HOLD}:
            assert (command.steering, command.throttle) == (0.0, 0.0)


def test_deadline_miss_holds_one_tick_then_neutral() -> None:
    limits = SafetyLimits(steering_slew_per_tick=2.0, throttle_slew_per_tick=2.0)
    state = GovernorState()
    command, state = govern(state, GovernorInput(tick=0, raw=(0.3, 0.4)), limits)
    assert (command.steering, command.throttle, command.reason) == (0.3, 0.4, Reason.OK)
    command, state = govern(state, GovernorInput(tick=1, deadline_missed=True), limits)
    assert (command.steering, command.throttle, command.reason) == (0.3, 0.4, Reason.HOLD)
    command, state = govern(state, GovernorInput(tick=2, deadline_missed=True), limits)
    assert (command.steering, command.throttle, command.reason) == (0.0, 0.0, Reason.DEADLINE_MISS)
    command, state = govern(state, GovernorInput(tick=3, raw=(0.3, 0.4)), limits)
    assert command.reason is Reason.OK
    command, state = govern(state, GovernorInput(tick=4, deadline_missed=True), limits)
    assert command.reason is Reason.HOLD  # a good tick resets the hold allowance


def test_clamp_and_slew_examples() -> None:
    limits = SafetyLimits(
        steering_max=0.8,
        throttle_max=0.5,
        throttle_min=-0.2,
        steering_slew_per_tick=0.5,
        throttle_slew_per_tick=0.1,
    )
    state = GovernorState()
    command, state = govern(state, GovernorInput(tick=0, raw=(0.3, 0.05)), limits)
    assert (command.steering, command.throttle, command.reason) == (0.3, 0.05, Reason.OK)
    command, state = govern(state, GovernorInput(tick=1, raw=(0.5, 2.0)), limits)
    # clamped to 0.5, then slewed to 0.05 + 0.1
    assert command.steering == 0.5 and command.throttle == pytest.approx(0.15)
    assert command.reason is Reason.SLEW
    command, state = govern(state, GovernorInput(tick=2, raw=(0.9, 0.15)), limits)
    assert (command.steering, command.reason) == (0.8, Reason.CLAMPED)
    # Braking is never slowed down; reversing goes through neutral.
    command, state = govern(state, GovernorInput(tick=3, raw=(0.8, 0.0)), limits)
    assert command.throttle == 0.0 and command.reason is Reason.OK
    command, state = govern(state, GovernorInput(tick=4, raw=(0.8, -1.0)), limits)
    assert command.throttle == pytest.approx(-0.1) and command.reason is Reason.SLEW


def test_rearm_while_the_bridge_still_reports_estop_stays_latched() -> None:
    limits = SafetyLimits()
    state = GovernorState()
    _, state = govern(state, GovernorInput(tick=0, estop=True), limits)
    command, state = govern(state, GovernorInput(tick=1, estop=True, rearm=True), limits)
    assert command.reason is Reason.ESTOP and state.estop_latched
    command, state = govern(state, GovernorInput(tick=2, raw=(0.1, 0.1)), limits)
    assert command.reason is Reason.ESTOP
    command, state = govern(state, GovernorInput(tick=3, raw=(0.1, 0.1), rearm=True), limits)
    assert command.reason is Reason.OK and not state.estop_latched


def test_shutdown_is_neutral_and_disarmed() -> None:
    command, state = govern(
        GovernorState(0.5, 0.5),
        GovernorInput(tick=9, raw=(0.5, 0.5), shutdown=True),
        SafetyLimits(),
    )
    assert (command.steering, command.throttle, command.reason) == (0.0, 0.0, Reason.SHUTDOWN)
    assert not command.armed


@pytest.mark.parametrize(
    "changes",
    [
        {"steering_max": 0.0},
        {"steering_max": 1.5},
        {"throttle_max": -0.1},
        {"throttle_min": 0.1},
        {"throttle_slew_per_tick": 0.0},
        {"steering_slew_per_tick": math.nan},
        {"hold_ticks": -1},
    ],
)
def test_limits_that_exclude_neutral_or_make_no_sense_are_refused(changes: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(changes))):
        SafetyLimits(**changes)
