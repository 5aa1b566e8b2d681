"""The level and message of ``zipmvs_node``'s /diagnostics status, with the usual meaning of each level.

* ERROR: callbacks or inferences failed since the last report (the errors are in the log).
* WARN: an input that was flowing went stale (nothing for ``stale_s``), depth has not come out for
  the silence window (with the reason), inputs were dropped since the last report, or no depth yet.
* OK: depth maps are coming out, nothing failed or went stale. Only then.

:func:`assess` is pure (no clock, no rclpy): the node passes what it knows and publishes the
answer from a timer, so a node whose inputs all stopped still reports it.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels

INPUTS = ("images", "poses", "camera_infos")


@dataclass(frozen=True)
class HealthFacts:
    """What the status is made from.

    Attributes:
        now_s: monotonic time now.
        counts: input counters (``images``, ``poses``, ``camera_infos``: messages received so far).
        last_arrival_s: monotonic time each input last arrived (missing: never).
        topics: resolved topic of each input.
        stale_s: an input that arrived at least twice and then not for this long is stale.
        errors: counters that grew since the last report and mean a failure
            (``callback_errors``, ``inference_failed``), with their growth.
        drops: drop counters that grew since the last report.
        depth_published: depth maps published so far.
        last_depth_s: monotonic time of the last depth map (-inf before any).
        silence_s: no depth for this long is not "flowing".
        silence_reason: the last silence explanation ("" when none).
    """

    now_s: float
    counts: Mapping[str, int]
    last_arrival_s: Mapping[str, float]
    topics: Mapping[str, str]
    stale_s: float
    errors: Mapping[str, int] = field(default_factory=dict)
    drops: Sequence[str] = ()
    depth_published: int = 0
    last_depth_s: float = float("-inf")
    silence_s: float = 5.0
    silence_reason: str = ""


def stale_inputs(facts: HealthFacts) -> dict[str, float]:
    """Inputs that were flowing (two messages or more) and stopped: name -> seconds since the last."""
    out: dict[str, float] = {}
    for name in INPUTS:
        last = facts.last_arrival_s.get(name)
        if last is None or facts.counts.get(name, 0) < 2:
            continue
        age = facts.now_s - last
        if age > facts.stale_s:
            out[name] = age
    return out


def assess(facts: HealthFacts) -> tuple[int, str]:
    """(level, message) of the status (see the module docstring); the worst level, every reason."""
    level = OK
    parts: list[str] = []
    if facts.errors:
        level = ERROR
        parts.append("errors since the last report: " + ", ".join(f"{k} +{v}" for k, v in sorted(facts.errors.items()))
                     + " (see the log)")
    stale = stale_inputs(facts)
    if stale:
        level = max(level, WARN)
        parts.append("stale: " + ", ".join(f"no {name} on {facts.topics.get(name, name)} for {age:.1f} s"
                                           for name, age in stale.items()))
    if facts.silence_reason:
        level = max(level, WARN)
        parts.append(f"no depth: {facts.silence_reason}")
    elif facts.depth_published == 0:
        level = max(level, WARN)
        parts.append("waiting for keyframes: no depth map yet")
    elif facts.now_s - facts.last_depth_s > facts.silence_s:
        level = max(level, WARN)
        parts.append(f"no depth for {facts.now_s - facts.last_depth_s:.1f} s")
    if facts.drops:
        level = max(level, WARN)
        parts.append("dropped since the last report: " + ", ".join(facts.drops))
    if level == OK:
        age = facts.now_s - facts.last_depth_s
        return OK, f"depth flowing: {facts.depth_published} map(s), the last {age:.1f} s ago"
    return level, "; ".join(parts)
