"""The /diagnostics level and message of zipmvs_node (pure: zipmvs_ros.ros.health.assess)."""
from __future__ import annotations

from zipmvs_ros.ros.health import ERROR, OK, WARN, HealthFacts, assess, stale_inputs

TOPICS = {"images": "/cam/image", "poses": "/cam/pose", "camera_infos": "/cam/info"}


def _facts(**kw: object) -> HealthFacts:
    base: dict[str, object] = dict(now_s=100.0, counts={"images": 50, "poses": 50, "camera_infos": 50},
                                   last_arrival_s={"images": 99.9, "poses": 99.9, "camera_infos": 99.9},
                                   topics=TOPICS, stale_s=3.0, depth_published=10, last_depth_s=99.5,
                                   silence_s=5.0)
    base.update(kw)
    return HealthFacts(**base)  # type: ignore[arg-type]


def test_ok_only_while_depth_flows() -> None:
    assert assess(_facts()) == (OK, "depth flowing: 10 map(s), the last 0.5 s ago")
    assert assess(_facts(depth_published=0, last_depth_s=float("-inf"))) == (
        WARN, "waiting for keyframes: no depth map yet")
    level, message = assess(_facts(last_depth_s=90.0))
    assert level == WARN and message == "no depth for 10.0 s"
    level, message = assess(_facts(silence_reason="no images on /cam/image"))
    assert level == WARN and message == "no depth: no images on /cam/image"


def test_inputs_that_stop_are_stale_and_a_single_message_never_is() -> None:
    facts = _facts(last_arrival_s={"images": 91.0, "poses": 99.0, "camera_infos": 10.0},
                   counts={"images": 50, "poses": 50, "camera_infos": 1})
    assert stale_inputs(facts) == {"images": 9.0}  # one latched CameraInfo is not a flow
    level, message = assess(facts)
    assert level == WARN and message == "stale: no images on /cam/image for 9.0 s"


def test_errors_are_error_level_and_drops_warn() -> None:
    level, message = assess(_facts(errors={"callback_errors": 2}, drops=["dropped_bad_image"]))
    assert level == ERROR
    assert message == ("errors since the last report: callback_errors +2 (see the log); "
                       "dropped since the last report: dropped_bad_image")
    assert assess(_facts(drops=["dropped_no_pose"])) == (WARN, "dropped since the last report: dropped_no_pose")
