"""Why ``zipmvs_node`` published no depth: the reasons, with numbers, from its counters.

The node keeps counters of everything that happens to an input (see ``INPUT_COUNTERS`` in
:mod:`zipmvs_ros.ros.node`). When inputs arrive but no depth was published for
``diagnostics.silence_s`` seconds, :class:`SilenceMonitor` compares the counters with their values
at the start of that window and :func:`silence_reasons` names what stopped the frames, e.g.::

    no depth published for 5.0 s while inputs arrive (24 images, 24 poses, 0 CameraInfo):
    24 image(s) dropped: no valid CameraInfo on /camera/camera_info

No rclpy here, so the reasons are testable on their own.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass


@dataclass(frozen=True)
class SilenceFacts:
    """What the node knows besides its counters when it explains a silence.

    Attributes:
        image_topic, camera_info_topic, pose_topic: resolved input topic names.
        pose_tolerance_s: ``sync.pose_tolerance_s``.
        max_wait_s: ``sync.max_wait_s``.
        has_camera_info: a valid CameraInfo was received.
        images_waiting: images waiting for their pose now.
        translation_ratio: largest camera motion / scene depth since the last keyframe (NaN if none).
        rotation_deg: largest rotation since the last keyframe (NaN if none).
        scene_depth: the scene depth the keyframe test uses (m).
        min_translation_ratio, min_rotation_deg: the keyframe thresholds.
        min_sources: ``views.min_sources``.
        best_source_score: best view score of the last keyframe without enough sources (NaN if none).
        min_score: ``views.min_score``.
        saturation: description of the last saturated map ("" if none).
        inference_median_s: median network time (NaN before any).
        worker_busy_s: how long the current inference has run (0 when idle).
        type_mismatches: input topics with publishers of a type the node does not read (one line each).
    """

    image_topic: str
    camera_info_topic: str
    pose_topic: str
    pose_tolerance_s: float
    max_wait_s: float
    has_camera_info: bool
    images_waiting: int
    translation_ratio: float
    rotation_deg: float
    scene_depth: float
    min_translation_ratio: float
    min_rotation_deg: float
    min_sources: int
    best_source_score: float
    min_score: float
    saturation: str
    inference_median_s: float
    worker_busy_s: float
    type_mismatches: tuple[str, ...] = ()


def silence_reasons(delta: Mapping[str, int], facts: SilenceFacts) -> list[str]:
    """Reasons, most upstream first, why the inputs counted in ``delta`` gave no depth.

    Args:
        delta: growth of each counter over the silent window (missing names count as 0).
        facts: the node's state (see :class:`SilenceFacts`).
    """
    d = {k: int(v) for k, v in delta.items()}
    get = d.get
    out: list[str] = list(facts.type_mismatches)
    if get("images", 0) == 0:
        out.append(f"no images on {facts.image_topic}")
    if get("dropped_no_camera_info", 0):
        out.append(f"{d['dropped_no_camera_info']} image(s) dropped: no valid CameraInfo on {facts.camera_info_topic}"
                   + (f" ({d['rejected_camera_info']} CameraInfo rejected)" if get("rejected_camera_info", 0) else ""))
    undecodable = sum(get(k, 0) for k in ("dropped_bad_encoding", "dropped_bad_image", "dropped_size_mismatch",
                                            "dropped_decode_error", "dropped_too_large"))
    if undecodable:
        out.append(f"{undecodable} image(s) could not be used (encoding, size or corrupt data; see the warnings)")
    if get("dropped_out_of_order", 0):
        out.append(f"{d['dropped_out_of_order']} image(s) or pose(s) dropped: stamps older than the newest "
                   "(out of order; see the warnings)")
    if get("dropped_no_pose", 0):
        out.append(f"{d['dropped_no_pose']} image(s) had no pose within {facts.pose_tolerance_s:g} s of their stamp "
                   f"on {facts.pose_topic} ({get('poses', 0)} pose(s) received, "
                   f"{get('rejected_pose', 0)} rejected)")
    elif get("images", 0) and get("poses", 0) == 0 and facts.images_waiting:
        out.append(f"{facts.images_waiting} image(s) waiting up to {facts.max_wait_s:g} s for a pose on "
                   f"{facts.pose_topic}: no pose received")
    posed = get("posed_frames", 0)
    if posed and get("keyframes", 0) == 0:
        out.append(f"no keyframe admitted from {posed} posed frame(s): motion below threshold, the camera moved "
                   f"{facts.translation_ratio:.3g} x the scene depth {facts.scene_depth:.3g} m (needs > "
                   f"{facts.min_translation_ratio:g}) and turned {facts.rotation_deg:.3g} deg (needs > "
                   f"{facts.min_rotation_deg:g}) since the last keyframe")
    if get("keyframes_without_sources", 0):
        score = ("no earlier keyframe to pair with" if facts.best_source_score != facts.best_source_score else
                 f"best view score {facts.best_source_score:.3g} at the scene depth {facts.scene_depth:.3g} m, "
                 f"needs > {facts.min_score:g}")
        out.append(f"{d['keyframes_without_sources']} keyframe(s) had fewer than {facts.min_sources} usable source "
                   f"view(s) ({score}; the camera needs a baseline that sees the same scene, and a scene depth "
                   "far from the true one, e.g. from a wrong fixed depth range, scores every view 0)")
    if get("keyframes_without_range", 0):
        out.append(f"{d['keyframes_without_range']} keyframe(s) had no trusted depth range (too few triangulated "
                   "points, too little baseline or outliers; see the warnings and depth_range_note): the camera "
                   "needs to move a few % of the scene depth over textured surfaces")
    if get("depth_saturated", 0):
        out.append(f"{d['depth_saturated']} depth map(s) saturated at the range bounds ({facts.saturation})")
    if get("dropped_newest_wins", 0):
        out.append(f"inference is slower than input: {d['dropped_newest_wins']} keyframe(s) dropped (newest wins), "
                   f"inference median {facts.inference_median_s:.3g} s")
    if get("inference_failed", 0):
        out.append(f"{d['inference_failed']} inference(s) failed (see the errors)")
    if not out and facts.worker_busy_s > 0:
        out.append(f"inference running for {facts.worker_busy_s:.1f} s (median {facts.inference_median_s:.3g} s)")
    if not out:
        out.append(f"{get('images', 0)} image(s) arrived but none reached the network "
                   f"({facts.images_waiting} waiting for a pose)")
    return out


class SilenceMonitor:
    """Detects "inputs arrive, no depth comes out" windows of ``silence_s`` seconds.

    Args:
        silence_s: length of a silent window (> 0).
        input_names: counters that count arriving inputs.
    """

    def __init__(self, silence_s: float, input_names: tuple[str, ...] = ("images", "poses", "camera_infos")) -> None:
        self.silence_s = float(silence_s)
        self.input_names = input_names
        self._window_start: float | None = None
        self._snapshot: dict[str, int] = {}
        self.silent_windows = 0

    @property
    def window_start(self) -> float:
        """Start of the current window (monotonic s; -inf before the first check)."""
        return float("-inf") if self._window_start is None else self._window_start

    def output(self, now_s: float, counts: Mapping[str, int]) -> None:
        """A new window starts now (start-up, or a depth map was published)."""
        self._window_start = now_s
        self._snapshot = dict(counts)

    def check(self, now_s: float, counts: Mapping[str, int], last_output_s: float = float("-inf")
              ) -> dict[str, int] | None:
        """Counter growth of a window that just went silent (then a new window starts), else None.

        Args:
            now_s: monotonic time now.
            counts: the node's counters now.
            last_output_s: monotonic time of the last depth map (a later one restarts the window).
        """
        if self._window_start is None or last_output_s > self._window_start:
            self.output(now_s, counts)
            return None
        if now_s - self._window_start < self.silence_s:
            return None
        delta = {k: int(v) - self._snapshot.get(k, 0) for k, v in counts.items()}
        self.output(now_s, counts)
        if not any(delta.get(k, 0) > 0 for k in self.input_names):
            return None  # nothing arrives: nothing to explain
        self.silent_windows += 1
        return delta
