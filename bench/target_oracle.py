"""Oracle stages for bench/target_accuracy.py: what attention and episodes make of exact inputs.

``--oracle gaze`` replaces the face, selector and gaze stages by :class:`TruthGazeStage`: each
FrameSet's gaze is the twin's true gaze ray of its frame (found by the frame's stamp, as the
scorer finds it), with the true head direction, from the face camera the head faces most. Everything after perception is the product's. With
the true robot pose (``--oracle pose``: registered through the twin's own rig) and the twin's own
rig (``--oracle rig``) these bound what the later stages and the calibration cost.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from bench.perception_twin import camera_relative_yaw_deg
from bench.target_score import frame_index
from bench.target_truth import SessionTruth


class TruthGazeStage:
    """ctx.gaze from the truth of the FrameSet's own frame (no perception)."""

    name = "gaze"

    def __init__(self, truth: SessionTruth, start_ns: Callable[[], int]) -> None:
        self.truth, self.start_ns = truth, start_ns
        self._index: dict[int, int] | None = None

    def process(self, frameset: Any, ctx: Any) -> None:
        from gazetable.core.geometry import yaw_pitch_deg
        from gazetable.core.types import GazeRay, vec3

        if self._index is None:
            self._index = frame_index(self.truth, self.start_ns())
        k = self._index.get(int(frameset.t_ref_ns))
        tr = self.truth
        if k is None or not tr.present[k] or not np.all(np.isfinite(tr.gaze_dir[k])):
            ctx.gaze = None
            return
        fwd = tr.head_R[k][:, 0]
        # the face camera the head faces most, as the selector would choose it
        cams = {sid: camera_relative_yaw_deg(tr.head_R[k], ctx.rig.sensor(sid).T_table_sensor)
                for sid in frameset.frames if ctx.rig.sensor(sid).role == "face_cam"}
        ref = min(cams, key=cams.__getitem__) if cams else ""
        ctx.selected_sensor = ref
        ctx.gaze = GazeRay(frameset.t_ref_ns, vec3(tr.origin_mm[k]), vec3(tr.gaze_dir[k]), 0.9, ref, "face",
                           head_direction=vec3(fwd), head_yaw_deg=float(yaw_pitch_deg(fwd)[0]))

    def close(self) -> None:
        pass


def truth_gaze(truth: SessionTruth, start_ns: Callable[[], int]) -> Callable[[list[Any]], list[Any]]:
    """A hook for run_pass: the perception stages' specs (face, selector, gaze) replaced by the truth's."""
    from gazetable.service.pipeline_spec import ANALYSIS, StageSpec

    def replace(specs: list[Any]) -> list[Any]:
        for sp in specs[:3]:
            sp.stage.close()
        return [StageSpec(TruthGazeStage(truth, start_ns), ANALYSIS, writes=("gaze", "selected_sensor")), *specs[3:]]
    return replace
