"""Shared expectations of the SIL tests."""

from __future__ import annotations

from typing import Any

# What an evaluation document (`mac-sil eval --json`, a drive result's `document()`) holds.
EVAL_DOCUMENT_KEYS = (
    "laps_completed",
    "lap_times_s",
    "lap_time_mean_s",
    "lap_time_std_s",
    "deviations",
    "collisions",
    "response_s",
    "cte_mean_m",
    "loop",
)


def assert_eval_document_keys(document: dict[str, Any]) -> None:
    missing = [key for key in EVAL_DOCUMENT_KEYS if key not in document]
    assert not missing, f"evaluation document lacks {missing}"
